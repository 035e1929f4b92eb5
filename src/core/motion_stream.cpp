// Streaming MotionNet (include/insmos/motion_stream.hpp): MotionNet::forward's layers on the
// current scan's slice, the past slices read from the cache.
#include "insmos/motion_stream.hpp"

#include <algorithm>
#include <cstdlib>
#include <stdexcept>
#include <string>

namespace insmos {

namespace {
constexpr Vec4i kDownStride{2, 2, 2, 1};  // motion_net.cpp's (the down convs' factor)

// The rows of `current` followed by those of every past part's features number `index`.
template <typename Past>
FeatureMatrix stack_rows(const FeatureMatrix& current, const Past& past, size_t index) {
  int64_t rows = current.rows();
  for (const auto& [j, layer] : past) rows += layer->feats[index].rows();
  FeatureMatrix out(rows, current.cols());
  int64_t r = current.rows();
  out.topRows(current.rows()) = current;
  for (const auto& [j, layer] : past) {
    const FeatureMatrix& f = layer->feats[index];
    if (f.cols() != current.cols()) throw std::logic_error("MotionStream: a cached slice has another width");
    out.middleRows(r, f.rows()) = f;
    r += f.rows();
  }
  return out;
}

// The current slice's set stacked with the past slices' sites at their times −j, and the
// current slice within it.
template <typename Past>
std::pair<int, int> stacked_sets(CoordinateManager& m, int current_id, const Past& past) {
  std::vector<CoordinateManager::PastSites> parts;
  for (const auto& [j, layer] : past) parts.push_back({-j, &layer->sites});
  const int all = m.add_stacked(current_id, parts);
  return {all, m.time_slice(all, 0)};
}
}  // namespace

MotionStream::MotionStream(const MotionNet& net, double delta_t)
    : net_(net), delta_t_(delta_t), reach_(std::max(temporal_reach(net.stem_kernel_), temporal_reach(net.block_kernel_))) {
  if (net.block_kernel_.pad[3] != net.block_kernel_.size[3] - 1 || net.stem_kernel_.pad[3] != net.stem_kernel_.size[3] - 1)
    throw std::invalid_argument("MotionStream needs a causal MotionNet (motion_net.causal)");
  if (!(delta_t > 0)) throw std::invalid_argument("MotionStream: delta_t must be positive");
}

void MotionStream::clear() {
  cache_.clear();
  anchor_.reset();
  last_stamp_.reset();
}

int64_t MotionStream::cached_bytes() const {
  int64_t bytes = 0;
  auto add = [&](const Layer& l) {
    bytes += static_cast<int64_t>(l.sites.size() * sizeof(int32_t));
    for (const FeatureMatrix& f : l.feats) bytes += static_cast<int64_t>(f.size() * sizeof(float));
  };
  for (const Scan& s : cache_) {
    add(s.stem);
    for (const Layer& l : s.down) add(l);
    for (const Layer& l : s.up) add(l);
  }
  return bytes;
}

std::array<int64_t, 3> MotionStream::anchor_for(const std::array<int64_t, 3>& scan_anchor) {
  if (!anchor_ || cache_.empty()) {
    anchor_ = scan_anchor;
    return *anchor_;
  }
  bool far = false;
  for (size_t d = 0; d < 3; ++d) far = far || std::llabs(scan_anchor[d] - (*anchor_)[d]) > kReanchorCells;
  if (!far) return *anchor_;
  // Every cached site moves by old − new anchor, a multiple of 8 cells: whole cells at every level.
  std::array<int32_t, 3> shift{};
  for (size_t d = 0; d < 3; ++d) shift[d] = static_cast<int32_t>((*anchor_)[d] - scan_anchor[d]);
  auto move = [&](Layer& l) {
    for (size_t k = 0; k < l.sites.size(); k += 4)
      for (size_t d = 0; d < 3; ++d) l.sites[k + d] += shift[d];
  };
  for (Scan& s : cache_) {
    move(s.stem);
    for (Layer& l : s.down) move(l);
    for (Layer& l : s.up) move(l);
  }
  anchor_ = scan_anchor;
  return *anchor_;
}

void MotionStream::drop_unreachable(double stamp) {
  // A later scan (stamp s' > stamp) reads, as offset j <= reach, a scan within delta_t / 2 of
  // s' − j·delta_t (ScanWindow): never one older than stamp − reach·delta_t − delta_t / 2. The
  // margin of a whole delta_t keeps rounding in the window's stamp arithmetic on the safe side.
  const double oldest = stamp - (reach_ + 1) * delta_t_;
  while (!cache_.empty() && cache_.front().stamp < oldest) cache_.pop_front();
}

SparseTensor MotionStream::block(const SparseTensor& x, const PastLayers& past, const MotionNet::Block& b,
                                 Layer& keep, std::pair<int, int>& sets) const {
  // As basic_block (padded_conv.cpp): h = relu(conv1(x)), out = relu(conv2(h) + shortcut(x)),
  // each conv from the stacked (current + past) set onto the current slice.
  CoordinateManager& m = *x.manager;
  ThreadPool* pool = m.pool();
  if (sets.first < 0) sets = stacked_sets(m, x.set_id, past);
  const auto [all, cur] = sets;
  const KernelMap& map = m.kernel_map(all, cur, net_.block_kernel_, x.stride());
  FeatureMatrix h = apply_padded(map, stack_rows(x.feats, past, 0), b.conv1, Epilogue{true, nullptr}, pool);
  const FeatureMatrix skip = b.has_shortcut ? linear(x, b.shortcut).feats : x.feats;
  FeatureMatrix out = apply_padded(map, stack_rows(h, past, 1), b.conv2, Epilogue{true, &skip}, pool);
  keep.sites = m.set(x.set_id).coords;
  keep.feats.clear();
  keep.feats.push_back(x.feats);
  keep.feats.push_back(std::move(h));
  return SparseTensor(&m, cur, std::move(out));
}

FeatureMatrix MotionStream::push(uint64_t id, double stamp, std::vector<int32_t> sites, const std::vector<Past>& past,
                                 ThreadPool* pool, StageMarks* marks) {
  const bool times = marks && marks->active();
  auto mark = [&](const std::string& name) {
    if (times) marks->mark(name);
  };
  if (last_stamp_ && !(stamp > *last_stamp_)) {  // the window restarted: its old scans are gone
    const std::optional<std::array<int64_t, 3>> anchor = anchor_;
    clear();
    anchor_ = anchor;  // the caller's sites are relative to it
  }
  for (size_t k = 3; k < sites.size(); k += 4)
    if (sites[k] != 0) throw std::invalid_argument("MotionStream::push: the current scan's sites need t = 0");
  // The cached window scans, by offset (a window scan that never reached the core has none).
  std::vector<std::pair<int, const Scan*>> cached;
  for (const Past& p : past) {
    if (p.j < 1 || p.j > reach_) continue;
    for (const Scan& s : cache_)
      if (s.id == p.id) cached.emplace_back(p.j, &s);
  }
  auto past_of = [&](int reach, auto layer_of) {
    PastLayers out;
    for (const auto& [j, s] : cached)
      if (j <= reach) out.emplace_back(j, &layer_of(*s));
    return out;
  };

  Scan scan{id, stamp, {}, {}, {}};
  const Epilogue relu{true, nullptr};
  CoordinateManager m(pool);
  const SparseTensor x = window_tensor(m, std::move(sites));
  mark("motion_net.input");
  std::array<SparseTensor, 4> levels;
  const int stem_reach = temporal_reach(net_.stem_kernel_);
  if (stem_reach == 0) {
    levels[0] = subm_conv(x, net_.stem_kernel_, net_.stem_, relu);
  } else {
    const PastLayers p = past_of(stem_reach, [](const Scan& s) -> const Layer& { return s.stem; });
    const auto [all, cur] = stacked_sets(m, x.set_id, p);
    const SparseTensor xs(&m, all, stack_rows(x.feats, p, 0));
    levels[0] = subm_conv(xs, cur, net_.stem_kernel_, net_.stem_, relu);
    scan.stem.sites = m.set(x.set_id).coords;
    scan.stem.feats.push_back(x.feats);
  }
  mark("motion_net.stem");
  const int reach = temporal_reach(net_.block_kernel_);
  // The stacked set (and so the kernel map) of each level: down.i's block (level i + 1) and
  // up.(1 − i)'s (the same level's sites, the skip's, in the same order, now and in every
  // cached scan) share it; up.2's (level 0) is its own.
  std::array<std::pair<int, int>, 4> level_sets;
  level_sets.fill({-1, -1});
  for (size_t i = 0; i < 3; ++i) {
    const MotionNet::Block& b = net_.down_[i];
    const SparseTensor dn = strided_conv(levels[i], net_.down_kernel_, kDownStride, b.conv, relu);
    const PastLayers p = past_of(reach, [i](const Scan& s) -> const Layer& { return s.down[i]; });
    levels[i + 1] = block(dn, p, b, scan.down[i], level_sets[i + 1]);
    mark("motion_net.down." + std::to_string(i));
  }
  SparseTensor y = std::move(levels[3]);
  for (size_t i = 0; i < 3; ++i) {
    const MotionNet::Block& b = net_.up_[i];
    const SparseTensor& skip = levels[2 - i];
    SparseTensor u = transposed_conv(y, skip.set_id, net_.down_kernel_, b.conv, relu);
    const SparseTensor c = concat({&u, &skip});
    u = SparseTensor();
    const PastLayers p = past_of(reach, [i](const Scan& s) -> const Layer& { return s.up[i]; });
    y = block(c, p, b, scan.up[i], level_sets[2 - i]);
    levels[2 - i].feats = FeatureMatrix();  // the skip is no longer needed
    mark("motion_net.up." + std::to_string(i));
  }
  FeatureMatrix logits = linear(y, net_.out_).feats;
  mark("motion_net.out");
  cache_.push_back(std::move(scan));
  last_stamp_ = stamp;
  drop_unreachable(stamp);
  return logits;
}

}  // namespace insmos
