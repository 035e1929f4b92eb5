// Coordinate sets, their hash, strided output sites and kernel maps (docs/SPARSE_CONV.md).
#include "insmos/nn/sparse_tensor.hpp"

#include <algorithm>
#include <limits>
#include <numeric>
#include <sstream>

namespace insmos {

namespace {

constexpr int32_t kBias = 1 << (kCoordBits - 1);

std::string site_string(const int32_t* c, int dim) {
  std::ostringstream s;
  s << '(';
  for (int d = 0; d < dim; ++d) s << (d ? ", " : "") << c[d];
  s << ')';
  return s.str();
}

int64_t floor_div(int64_t a, int64_t b) {
  int64_t q = a / b;
  if ((a % b != 0) && ((a < 0) != (b < 0))) --q;
  return q;
}

int64_t floor_mod(int64_t a, int64_t b) { return a - floor_div(a, b) * b; }

/// Floor division by a positive constant; shifts when it is a power of two (strides and stride
/// factors always are in the model), so the per-site loops need no integer division.
struct Divider {
  int64_t d = 1;
  int shift = 0;  // -1: not a power of two
  explicit Divider(int64_t divisor) : d(divisor) {
    shift = -1;
    for (int b = 0; b < 62; ++b)
      if (divisor == (int64_t(1) << b)) shift = b;
  }
  int64_t div(int64_t a) const { return shift >= 0 ? (a >> shift) : floor_div(a, d); }  // floor
  int64_t mod(int64_t a) const { return shift >= 0 ? (a & (d - 1)) : floor_mod(a, d); }  // in [0, d)
};

void check_dim(int dim) {
  if (dim < 1 || dim > kMaxSparseDim)
    throw std::invalid_argument("sparse tensors have 1 to 4 dimensions, got " + std::to_string(dim));
}

}  // namespace

// ---------------------------------------------------------------- packing
uint64_t pack(const int32_t* c, int dim) {
  for (int d = 0; d < dim; ++d)
    if (c[d] < -kCoordLimit || c[d] > kCoordLimit)
      throw std::out_of_range("coordinate " + std::to_string(d) + " of site " + site_string(c, dim) +
                              " outside +-" + std::to_string(kCoordLimit) + " grid cells: cannot pack it");
  return pack_unchecked(c, dim);
}

void unpack(uint64_t key, int dim, int32_t* c) {
  for (int d = 0; d < dim; ++d)
    c[d] = static_cast<int32_t>((key >> (kCoordBits * d)) & ((1u << kCoordBits) - 1)) - kBias;
}

// ---------------------------------------------------------------- the hash
void CoordHash::allocate(int64_t n) {
  int64_t cap = 16;
  int bits = 4;
  while (cap < 2 * n) {
    cap *= 2;
    ++bits;
  }
  slots_.assign(static_cast<size_t>(cap), Slot{0, -1, 0});
  mask_ = static_cast<uint64_t>(cap - 1);
  shift_ = 64 - bits;
  size_ = 0;
}

void CoordHash::reserve(int64_t n) { allocate(n); }

int32_t CoordHash::insert(uint64_t key, int32_t value) {
  if (slots_.empty() || 2 * (size_ + 1) > capacity()) {
    // grow (or create) and re-insert
    std::vector<Slot> old;
    old.swap(slots_);
    allocate(std::max<int64_t>(2 * (size_ + 1), static_cast<int64_t>(old.size())));
    for (const Slot& s : old)
      if (s.key) {
        uint64_t i = slot_of(s.key);
        while (slots_[i].key) i = (i + 1) & mask_;
        slots_[i] = s;
        ++size_;
      }
  }
  uint64_t i = slot_of(key);
  for (;;) {
    Slot& s = slots_[i];
    if (s.key == key) return s.value;
    if (s.key == 0) {
      s.key = key;
      s.value = value;
      ++size_;
      return value;
    }
    i = (i + 1) & mask_;
  }
}

void CoordHash::build(const uint64_t* keys, int64_t n, ThreadPool* pool) {
  if (n > std::numeric_limits<int32_t>::max())
    throw std::invalid_argument("a coordinate set holds at most 2^31 - 1 sites");
  allocate(n);
  Slot* slots = slots_.data();
  const uint64_t mask = mask_;
  parallel_ranges(pool, n, 16384, [&](int64_t b, int64_t e, int) {
    for (int64_t r = b; r < e; ++r) {
      const uint64_t key = keys[r];
      uint64_t i = slot_of(key);
      for (;;) {
        uint64_t* kp = &slots[i].key;
        uint64_t cur = __atomic_load_n(kp, __ATOMIC_RELAXED);
        if (cur == 0) {
          uint64_t expected = 0;
          if (__atomic_compare_exchange_n(kp, &expected, key, false, __ATOMIC_RELAXED, __ATOMIC_RELAXED)) {
            slots[i].value = static_cast<int32_t>(r);
            break;
          }
          cur = expected;
        }
        if (cur == key)  // CoordinateManager::add names the site
          throw std::invalid_argument("duplicate key (row " + std::to_string(r) + ") in a coordinate set");
        i = (i + 1) & mask;
      }
    }
  });
  size_ = n;
}

// ---------------------------------------------------------------- kernels
Kernel Kernel::make(int dim, const Vec4i& size) {
  Vec4i pad{0, 0, 0, 0};
  for (int d = 0; d < dim; ++d) pad[d] = size[d] % 2 ? (size[d] - 1) / 2 : 0;
  return make(dim, size, pad);
}

Kernel Kernel::make(int dim, const Vec4i& size, const Vec4i& pad) {
  check_dim(dim);
  Kernel k;
  k.dim = dim;
  for (int d = 0; d < dim; ++d) {
    if (size[d] < 1) throw std::invalid_argument("kernel sizes must be >= 1");
    k.size[d] = size[d];
    k.pad[d] = pad[d];
  }
  return k;
}

Kernel Kernel::cube(int dim, int k) { return make(dim, Vec4i{k, k, k, k}); }

int Kernel::volume() const {
  int v = 1;
  for (int d = 0; d < dim; ++d) v *= size[d];
  return v;
}

Vec4i Kernel::tap(int k) const {
  Vec4i off{0, 0, 0, 0};
  for (int d = 0; d < dim; ++d) {
    off[d] = k % size[d] - pad[d];
    k /= size[d];
  }
  return off;
}

bool Kernel::symmetric() const {
  for (int d = 0; d < dim; ++d)
    if (size[d] % 2 == 0 || pad[d] != (size[d] - 1) / 2) return false;
  return true;
}

int64_t KernelMap::bytes() const {
  return static_cast<int64_t>(pairs.size() * sizeof(KernelPair) + tap_begin.size() * sizeof(int64_t) +
                              tile_begin.size() * sizeof(int64_t));
}

const CoordHash& CoordinateSet::hash() const {
  std::call_once(hash_once_, [this] {
    const int64_t n = size();
    std::vector<uint64_t> keys(static_cast<size_t>(n));
    for (int64_t r = 0; r < n; ++r) keys[r] = pack_unchecked(site(r), dim);
    hash_.build(keys.data(), n, nullptr);
  });
  return hash_;
}

// ---------------------------------------------------------------- sorting
namespace {

/// Stable sort of n sites by (t, z, y, x) (x fastest, i.e. ascending packed key): order[i] is
/// the item at sorted position i. LSD radix sort on a compact key (bounding-box relative
/// coordinates), 11-bit digits, constant digits skipped. `sorted_keys` (optional) receives the
/// compact keys in sorted order: equal keys are equal sites (the key is injective on the box).
void sort_sites(const int32_t* coords, int64_t n, int dim, std::vector<int32_t>& order,
                std::vector<uint64_t>* sorted_keys = nullptr) {
  order.resize(static_cast<size_t>(n));
  if (sorted_keys) sorted_keys->clear();
  if (n == 0) return;
  int32_t lo[kMaxSparseDim], hi[kMaxSparseDim];
  for (int d = 0; d < dim; ++d) lo[d] = hi[d] = coords[d];
  for (int64_t i = 1; i < n; ++i)
    for (int d = 0; d < dim; ++d) {
      lo[d] = std::min(lo[d], coords[i * dim + d]);
      hi[d] = std::max(hi[d], coords[i * dim + d]);
    }
  int shift[kMaxSparseDim], total = 0;
  for (int d = 0; d < dim; ++d) {
    shift[d] = total;
    const uint64_t range = static_cast<uint64_t>(int64_t(hi[d]) - lo[d]);
    int bits = 0;
    while (bits < 64 && (range >> bits)) ++bits;
    total += bits;
  }
  if (total > 64) throw std::out_of_range("coordinate ranges too large to sort");
  std::vector<uint64_t> key(static_cast<size_t>(n)), key2(static_cast<size_t>(n));
  std::vector<int32_t> idx2(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    uint64_t k = 0;
    for (int d = 0; d < dim; ++d) k |= static_cast<uint64_t>(int64_t(coords[i * dim + d]) - lo[d]) << shift[d];
    key[i] = k;
    order[i] = static_cast<int32_t>(i);
  }
  constexpr int kBits = 11, kBuckets = 1 << kBits;
  std::vector<int64_t> count(kBuckets);
  for (int sh = 0; sh < total; sh += kBits) {
    std::fill(count.begin(), count.end(), 0);
    for (int64_t i = 0; i < n; ++i) ++count[(key[i] >> sh) & (kBuckets - 1)];
    if (count[(key[0] >> sh) & (kBuckets - 1)] == n) continue;  // constant digit
    int64_t run = 0;
    for (int b = 0; b < kBuckets; ++b) {
      const int64_t c = count[b];
      count[b] = run;
      run += c;
    }
    for (int64_t i = 0; i < n; ++i) {
      const int64_t dst = count[(key[i] >> sh) & (kBuckets - 1)]++;
      key2[dst] = key[i];
      idx2[dst] = order[i];
    }
    key.swap(key2);
    order.swap(idx2);
  }
  if (sorted_keys) sorted_keys->swap(key);
}

/// Distinct sites of m items in order of first appearance, through one sort.
struct Unique {
  std::vector<int32_t> sorted;         // items in sorted (position) order, stable
  std::vector<int32_t> run_of_item;    // item -> position of its site
  std::vector<int32_t> site_of_run;    // position -> site
  std::vector<int32_t> first_of_site;  // site -> its first item
  int64_t n_sites() const { return static_cast<int64_t>(first_of_site.size()); }
};

Unique unique_first(const int32_t* coords, int64_t m, int dim) {
  Unique u;
  std::vector<uint64_t> keys;  // adjacent equal keys: the same site (no coordinate compares)
  sort_sites(coords, m, dim, u.sorted, &keys);
  u.run_of_item.resize(static_cast<size_t>(m));
  std::vector<int32_t> first_of_run;
  for (int64_t i = 0; i < m; ++i) {
    const int32_t item = u.sorted[i];
    if (i == 0 || keys[static_cast<size_t>(i)] != keys[static_cast<size_t>(i - 1)])
      first_of_run.push_back(item);  // stable sort: the first item of a run is its smallest
    u.run_of_item[item] = static_cast<int32_t>(first_of_run.size()) - 1;
  }
  u.site_of_run.resize(first_of_run.size());
  u.first_of_site.reserve(first_of_run.size());
  for (int64_t p = 0; p < m; ++p) {
    const int32_t r = u.run_of_item[p];
    if (first_of_run[r] == p) {
      u.site_of_run[r] = static_cast<int32_t>(u.first_of_site.size());
      u.first_of_site.push_back(static_cast<int32_t>(p));
    }
  }
  return u;
}

void compute_bbox(CoordinateSet& s) {
  const int64_t n = s.size();
  for (int d = 0; d < s.dim; ++d) {
    s.lo[d] = n ? std::numeric_limits<int32_t>::max() : 0;
    s.hi[d] = n ? std::numeric_limits<int32_t>::min() : 0;
  }
  for (int64_t r = 0; r < n; ++r) {
    const int32_t* c = s.site(r);
    for (int d = 0; d < s.dim; ++d) {
      s.lo[d] = std::min(s.lo[d], c[d]);
      s.hi[d] = std::max(s.hi[d], c[d]);
    }
  }
}

/// rank and sorted_keys from order (the sites must be packable).
void finish_set(CoordinateSet& s, std::vector<int32_t> order) {
  const int64_t n = s.size();
  s.rank.resize(static_cast<size_t>(n));
  s.sorted_keys.resize(static_cast<size_t>(n));
  for (int64_t p = 0; p < n; ++p) {
    s.rank[order[p]] = static_cast<int32_t>(p);
    s.sorted_keys[p] = pack_unchecked(s.site(order[p]), s.dim);
  }
  s.order = std::make_shared<const std::vector<int32_t>>(std::move(order));
  s.row_keys.clear();
  s.row_begin.clear();
  for (int64_t p = 0; p < n; ++p) {
    const uint64_t rk = s.sorted_keys[p] >> kCoordBits;
    if (p == 0 || rk != s.row_keys.back()) {
      s.row_keys.push_back(rk);
      s.row_begin.push_back(static_cast<int32_t>(p));
    }
  }
  s.row_begin.push_back(static_cast<int32_t>(n));
  compute_bbox(s);
}

// ---------------------------------------------------------------- map building helpers
/// Tile size: a power of two (>= tile_rows, at most 2^20).
int tile_size(int tile_rows) {
  int t = 1;
  while (t < tile_rows && t < (1 << 20)) t *= 2;
  return t;
}

/// Tile index of a map whose taps are sorted by output position.
void build_tiles(KernelMap& m, int tile_rows, ThreadPool* pool) {
  m.tile_rows = tile_size(tile_rows);
  const int64_t n_tiles = m.num_tiles();
  const int K = m.volume;
  m.tile_begin.assign(static_cast<size_t>((n_tiles + 1) * K), 0);
  parallel_ranges(pool, K, 1, [&](int64_t k0, int64_t k1, int) {
    for (int64_t k = k0; k < k1; ++k) {
      int64_t p = m.tap_begin[k];
      const int64_t end = m.tap_begin[k + 1];
      for (int64_t t = 0; t <= n_tiles; ++t) {
        const int64_t row = t * m.tile_rows;
        while (p < end && m.pairs[p].out < row) ++p;
        m.tile_begin[t * K + k] = p;
      }
    }
  });
}

void check_pair_counts(const KernelMap& m) {
  for (int k = 0; k < m.volume; ++k)
    if (m.tap_pairs(k) > std::numeric_limits<int32_t>::max())
      throw std::length_error("kernel map tap with more than 2^31 - 1 pairs");
}

/// Coordinate offset of tap k.
Vec4i tap_offset(const Kernel& kernel, int k, const Vec4i& dilation, int sign) {
  Vec4i off = kernel.tap(k);
  for (int d = 0; d < kernel.dim; ++d) off[d] *= sign * dilation[d];
  return off;
}

/// Key difference of an offset (valid where no field leaves its range).
uint64_t key_delta(const Vec4i& off, int dim) {
  int64_t delta = 0;
  for (int d = 0; d < dim; ++d) delta += static_cast<int64_t>(off[d]) * (int64_t(1) << (kCoordBits * d));
  return static_cast<uint64_t>(delta);
}

/// True when every output site plus every tap offset stays packable.
bool offsets_stay_packable(const CoordinateSet& dst, const Kernel& kernel, const Vec4i& dilation, int sign) {
  if (dst.size() == 0) return true;
  for (int k = 0; k < kernel.volume(); ++k) {
    const Vec4i off = tap_offset(kernel, k, dilation, sign);
    for (int d = 0; d < dst.dim; ++d)
      if (int64_t(dst.lo[d]) + off[d] < -kCoordLimit || int64_t(dst.hi[d]) + off[d] > kCoordLimit) return false;
  }
  return true;
}

/// Per-chunk results of a build: pairs tagged with their tap, in emission order.
struct ChunkPairs {
  std::vector<uint16_t> tap;
  std::vector<KernelPair> pair;
};

/// Assembles a map from per-chunk results of the computed taps (emission order inside a chunk
/// must be ascending output position per tap). mirror: tap K−1−k is tap k swapped, the centre
/// the identity (submanifold maps of symmetric kernels).
std::unique_ptr<KernelMap> assemble(const CoordinateSet& src, const CoordinateSet& dst, int K,
                                    std::vector<ChunkPairs>& chunks, bool mirror, const MapBuildOptions& opt,
                                    ThreadPool* pool) {
  auto m = std::make_unique<KernelMap>();
  m->volume = K;
  m->n_in = src.size();
  m->n_out = dst.size();
  m->in_order = src.order;
  m->out_order = dst.order;
  const int64_t n_chunks = static_cast<int64_t>(chunks.size());
  // counts per (chunk, tap)
  std::vector<int64_t> counts(static_cast<size_t>(n_chunks * K), 0);
  parallel_ranges(pool, n_chunks, 1, [&](int64_t c0, int64_t c1, int) {
    for (int64_t c = c0; c < c1; ++c)
      for (uint16_t t : chunks[c].tap) ++counts[c * K + t];
  });
  std::vector<int64_t> count(K, 0);
  for (int64_t c = 0; c < n_chunks; ++c)
    for (int k = 0; k < K; ++k) count[k] += counts[c * K + k];
  const int centre = K / 2;
  if (mirror) {
    for (int k = 0; k < centre; ++k) count[K - 1 - k] = count[k];
    count[centre] = dst.size();
  }
  m->tap_begin.assign(K + 1, 0);
  for (int k = 0; k < K; ++k) m->tap_begin[k + 1] = m->tap_begin[k] + count[k];
  m->pairs.resize(static_cast<size_t>(m->tap_begin[K]));
  // destinations of (chunk, tap), then copy (a chunk's pairs of one tap stay in order)
  std::vector<int64_t> dest(static_cast<size_t>(n_chunks * K));
  for (int k = 0; k < K; ++k) {
    int64_t run = m->tap_begin[k];
    for (int64_t c = 0; c < n_chunks; ++c) {
      dest[c * K + k] = run;
      run += counts[c * K + k];
    }
  }
  parallel_ranges(pool, n_chunks, 1, [&](int64_t c0, int64_t c1, int) {
    for (int64_t c = c0; c < c1; ++c) {
      int64_t* d = dest.data() + c * K;
      const ChunkPairs& cp = chunks[c];
      for (size_t h = 0; h < cp.pair.size(); ++h) m->pairs[d[cp.tap[h]]++] = cp.pair[h];
    }
  });
  chunks.clear();
  chunks.shrink_to_fit();
  if (mirror) {
    KernelPair* ctr = m->pairs.data() + m->tap_begin[centre];
    parallel_ranges(pool, dst.size(), 65536, [&](int64_t b, int64_t e, int) {
      for (int64_t r = b; r < e; ++r) ctr[r] = KernelPair{static_cast<int32_t>(r), static_cast<int32_t>(r)};
    });
    // tap K−1−k = tap k swapped: in positions both sides of a tap are monotone, so the swapped
    // list is already sorted by its new output
    parallel_ranges(pool, centre, 1, [&](int64_t k0, int64_t k1, int) {
      for (int64_t k = k0; k < k1; ++k) {
        const KernelPair* s = m->tap(static_cast<int>(k));
        KernelPair* d = m->pairs.data() + m->tap_begin[K - 1 - k];
        for (int64_t p = 0; p < count[k]; ++p) d[p] = KernelPair{s[p].out, s[p].in};
      }
    });
  }
  check_pair_counts(*m);
  build_tiles(*m, opt.tile_rows, pool);
  return m;
}

/// Taps a build computes: all, or (mirror) those below the centre.
std::vector<int> computed_taps(int K, bool mirror) {
  std::vector<int> taps;
  for (int k = 0; k < (mirror ? K / 2 : K); ++k) taps.push_back(k);
  return taps;
}

/// Merge build: for every (y, z, t) offset of the kernel ("row group") the output keys shifted
/// by it are ascending, so one forward-only pointer into the input's sorted keys finds, for each
/// output, the window of x offsets. Needs offsets_stay_packable(dst). Two passes over fixed
/// chunks of output positions: the first counts the pairs per (tile, tap) (which is also the
/// tile index), the second repeats the merge and writes every pair in place.
std::unique_ptr<KernelMap> build_merge(const CoordinateSet& src, const CoordinateSet& dst, const Kernel& kernel,
                                       const Vec4i& dilation, int sign, bool mirror, const MapBuildOptions& opt,
                                       ThreadPool* pool) {
  const int K = kernel.volume();
  const int kx = kernel.size[0];
  const int n_groups = K / kx;
  const int dim = dst.dim;
  if (sign != 1) throw std::logic_error("build_merge: only forward maps");
  const int64_t dilx = dilation[0];
  int dil_shift = -1;
  for (int b = 0; b < 31; ++b)
    if (dilx == (int64_t(1) << b)) dil_shift = b;
  struct Group {
    uint64_t delta;        // key delta of the (y, z, t) part
    int64_t dx_lo, dx_hi;  // x offsets of its first/last computed tap (ascending)
    int k0, n;             // first computed tap, number of computed taps (consecutive jx)
  };
  std::vector<Group> groups;
  const int limit = mirror ? K / 2 : K;
  for (int g = 0; g < n_groups; ++g) {
    const int k0 = g * kx;
    const int n = std::min(kx, limit - k0);
    if (n <= 0) break;
    Vec4i off = tap_offset(kernel, k0, dilation, sign);
    off[0] = 0;
    const int64_t a = (0 - kernel.pad[0]) * dilx, b = (n - 1 - kernel.pad[0]) * dilx;
    groups.push_back(Group{key_delta(off, dim), std::min(a, b), std::max(a, b), k0, n});
  }
  const uint64_t* A = src.sorted_keys.data();
  const uint64_t* B = dst.sorted_keys.data();
  const int64_t nA = src.size(), nB = dst.size();

  auto m = std::make_unique<KernelMap>();
  m->volume = K;
  m->n_in = nA;
  m->n_out = nB;
  m->in_order = src.order;
  m->out_order = dst.order;
  m->tile_rows = tile_size(opt.tile_rows);
  const int64_t TR = m->tile_rows;
  int tr_shift = 0;
  while ((int64_t(1) << tr_shift) < TR) ++tr_shift;
  const int64_t n_tiles = m->num_tiles();
  const int64_t chunk = std::max<int64_t>(1, (std::max(1, opt.chunk_rows) + TR - 1) / TR) * TR;

  // The merge of output positions [p0, p1) (p0 a multiple of TR): emit(tap, q, p) per pair.
  // Output x-runs are first matched with the input x-run of the shifted (y, z, t) by a merge over
  // the run keys (most (site, group) combinations have no neighbour: those runs are skipped
  // whole); inside a matched pair of runs a forward-only pointer finds each output's x window.
  // (Testing a fixed window of candidates without branches was measured slower.)
  const uint64_t* RA = src.row_keys.data();
  const uint64_t* RB = dst.row_keys.data();
  const int32_t* BA = src.row_begin.data();
  const int32_t* BB = dst.row_begin.data();
  const int64_t nRA = static_cast<int64_t>(src.row_keys.size());
  auto merge = [&](int64_t p0, int64_t p1, auto&& emit) {
    if (nA == 0) return;
    const int64_t r0 = std::upper_bound(BB, BB + dst.row_keys.size() + 1, static_cast<int32_t>(p0)) - BB - 1;
    for (const Group& g : groups) {
      const uint64_t dprefix = static_cast<uint64_t>(static_cast<int64_t>(g.delta) >> kCoordBits);
      int64_t ra = std::lower_bound(RA, RA + nRA, RB[r0] + dprefix) - RA;
      for (int64_t r = r0; BB[r] < p1; ++r) {
        const uint64_t target = RB[r] + dprefix;
        while (ra < nRA && RA[ra] < target) ++ra;
        if (ra == nRA) break;
        if (RA[ra] != target) continue;
        const int64_t q_end = BA[ra + 1];
        int64_t q = BA[ra];
        const int64_t pe = std::min<int64_t>(BB[r + 1], p1);
        for (int64_t p = std::max<int64_t>(BB[r], p0); p < pe; ++p) {
          const uint64_t base = B[p] + g.delta;
          const uint64_t lo = base + static_cast<uint64_t>(g.dx_lo), hi = base + static_cast<uint64_t>(g.dx_hi);
          while (q < q_end && A[q] < lo) ++q;
          for (int64_t q2 = q; q2 < q_end && A[q2] <= hi; ++q2) {
            const int64_t dx = static_cast<int64_t>(A[q2] - base);
            int jx;
            if (dil_shift >= 0) {
              if (dx & (dilx - 1)) continue;
              jx = static_cast<int>(dx >> dil_shift) + kernel.pad[0];
            } else {
              if (dx % dilx) continue;
              jx = static_cast<int>(dx / dilx) + kernel.pad[0];
            }
            if (jx < 0 || jx >= g.n) continue;
            emit(g.k0 + jx, q2, p);
          }
        }
      }
    }
  };

  // pass 1: pairs per (tile, tap)
  std::vector<int64_t> tb(static_cast<size_t>((n_tiles + 1) * K), 0);
  parallel_ranges(pool, nB, chunk, [&](int64_t p0, int64_t p1, int) {
    merge(p0, p1, [&](int k, int64_t, int64_t p) { ++tb[(p >> tr_shift) * K + k]; });
  });
  // tap sizes, then every computed tap's tile index as a prefix over tiles
  std::vector<int64_t> count(K, 0);
  for (int64_t t = 0; t < n_tiles; ++t)
    for (int k = 0; k < limit; ++k) count[k] += tb[t * K + k];
  const int centre = K / 2;
  if (mirror) {
    for (int k = 0; k < centre; ++k) count[K - 1 - k] = count[k];
    count[centre] = nB;
  }
  m->tap_begin.assign(K + 1, 0);
  for (int k = 0; k < K; ++k) m->tap_begin[k + 1] = m->tap_begin[k] + count[k];
  for (int k = 0; k < limit; ++k) {
    int64_t run = m->tap_begin[k];
    for (int64_t t = 0; t <= n_tiles; ++t) {
      const int64_t c = t < n_tiles ? tb[t * K + k] : 0;
      tb[t * K + k] = run;
      run += c;
    }
  }
  m->pairs.resize(static_cast<size_t>(m->tap_begin[K]));
  KernelPair* pairs = m->pairs.data();

  // pass 2: the pairs, in place
  parallel_ranges(pool, nB, chunk, [&](int64_t p0, int64_t p1, int) {
    std::vector<KernelPair*> cursor(K);
    for (int k = 0; k < K; ++k) cursor[k] = pairs + tb[(p0 >> tr_shift) * K + k];
    merge(p0, p1, [&](int k, int64_t q, int64_t p) {
      *cursor[k]++ = KernelPair{static_cast<int32_t>(q), static_cast<int32_t>(p)};
    });
  });

  if (mirror) {
    // centre: the identity; tap K−1−k: tap k swapped (both sides of a tap are monotone, so the
    // swapped list is sorted by its new output position)
    KernelPair* ctr = pairs + m->tap_begin[centre];
    parallel_ranges(pool, nB, 65536, [&](int64_t b, int64_t e, int) {
      for (int64_t r = b; r < e; ++r) ctr[r] = KernelPair{static_cast<int32_t>(r), static_cast<int32_t>(r)};
    });
    for (int64_t t = 0; t <= n_tiles; ++t) tb[t * K + centre] = m->tap_begin[centre] + std::min(t * TR, nB);
    parallel_ranges(pool, centre, 1, [&](int64_t k0, int64_t k1, int) {
      for (int64_t k = k0; k < k1; ++k) {
        const int64_t km = K - 1 - k;
        const KernelPair* s = pairs + m->tap_begin[k];
        KernelPair* d = pairs + m->tap_begin[km];
        for (int64_t p = 0; p < count[k]; ++p) d[p] = KernelPair{s[p].out, s[p].in};
        int64_t p = 0;
        for (int64_t t = 0; t <= n_tiles; ++t) {
          while (p < count[k] && d[p].out < t * TR) ++p;
          tb[t * K + km] = m->tap_begin[km] + p;
        }
      }
    });
  }
  m->tile_begin = std::move(tb);
  check_pair_counts(*m);
  return m;
}

/// Hash build: for every output site (in position order) and computed tap, probe the input's
/// hash; works for any offsets (queries outside the packable range are absent).
std::unique_ptr<KernelMap> build_hash(const CoordinateSet& src, const CoordinateSet& dst, const Kernel& kernel,
                                      const Vec4i& dilation, int sign, bool mirror, const MapBuildOptions& opt,
                                      ThreadPool* pool) {
  const int K = kernel.volume();
  const int dim = dst.dim;
  const std::vector<int> taps = computed_taps(K, mirror);
  const int nq = static_cast<int>(taps.size());
  std::vector<Vec4i> offs(nq);
  std::vector<uint64_t> deltas(nq);
  for (int q = 0; q < nq; ++q) {
    offs[q] = tap_offset(kernel, taps[q], dilation, sign);
    deltas[q] = key_delta(offs[q], dim);
  }
  const bool fast = offsets_stay_packable(dst, kernel, dilation, sign);
  const CoordHash& hash = src.hash();
  const std::vector<int32_t>& order = *dst.order;
  const int64_t nB = dst.size();
  const int64_t chunk = std::max(1, opt.chunk_rows);
  std::vector<ChunkPairs> chunks(static_cast<size_t>((nB + chunk - 1) / chunk));
  if (src.size() > 0)
    parallel_ranges(pool, nB, chunk, [&](int64_t p0, int64_t p1, int) {
      ChunkPairs& cp = chunks[p0 / chunk];
      // emission must be ascending in position per tap: collect per tap, then append
      std::vector<std::vector<KernelPair>> per(nq);
      std::vector<uint64_t> keys(2 * static_cast<size_t>(nq));
      auto site_keys = [&](int64_t p, uint64_t* out) {
        const uint64_t base = dst.sorted_keys[p];
        for (int q = 0; q < nq; ++q) {
          out[q] = base + deltas[q];
          if (opt.prefetch) hash.prefetch(out[q]);
        }
      };
      if (fast) site_keys(p0, keys.data());
      for (int64_t p = p0; p < p1; ++p) {
        if (fast) {
          const uint64_t* cur = keys.data() + ((p - p0) & 1) * nq;
          if (p + 1 < p1) site_keys(p + 1, keys.data() + ((p + 1 - p0) & 1) * nq);
          for (int q = 0; q < nq; ++q) {
            const int32_t i = hash.find(cur[q]);
            if (i >= 0) per[q].push_back(KernelPair{src.rank[i], static_cast<int32_t>(p)});
          }
        } else {
          const int32_t* c = dst.site(order[p]);
          for (int q = 0; q < nq; ++q) {
            int32_t s[kMaxSparseDim];
            for (int d = 0; d < dim; ++d)
              s[d] = static_cast<int32_t>(
                  std::clamp<int64_t>(int64_t(c[d]) + offs[q][d], -kCoordLimit - 1, kCoordLimit + 1));
            const int32_t i = src.find(s);
            if (i >= 0) per[q].push_back(KernelPair{src.rank[i], static_cast<int32_t>(p)});
          }
        }
      }
      for (int q = 0; q < nq; ++q) {
        cp.tap.insert(cp.tap.end(), per[q].size(), static_cast<uint16_t>(taps[q]));
        cp.pair.insert(cp.pair.end(), per[q].begin(), per[q].end());
      }
    });
  return assemble(src, dst, K, chunks, mirror, opt, pool);
}

/// The transpose of `fwd`: each tap swapped (still sorted, see assemble), orders swapped.
/// The map from a time slice `src` to a time slice `dst`, cut out of `parent`, a map between
/// supersets of theirs with the same roots (kernel and dilation alike): a slice's positions are
/// the last ones of its superset's (the time is the keys' top field), so the pairs whose ends lie
/// in both slices are a suffix of every tap (its pairs ascend in both positions), shifted.
std::unique_ptr<KernelMap> cut_map(const KernelMap& parent, const CoordinateSet& src, const CoordinateSet& dst,
                                   const MapBuildOptions& opt, ThreadPool* pool) {
  auto m = std::make_unique<KernelMap>();
  m->volume = parent.volume;
  m->n_in = src.size();
  m->n_out = dst.size();
  m->in_order = src.order;
  m->out_order = dst.order;
  const int32_t in0 = static_cast<int32_t>(parent.n_in - m->n_in), out0 = static_cast<int32_t>(parent.n_out - m->n_out);
  const int K = parent.volume;
  std::vector<int64_t> first(static_cast<size_t>(K));
  m->tap_begin.assign(static_cast<size_t>(K) + 1, 0);
  for (int k = 0; k < K; ++k) {
    const KernelPair* b = parent.tap(k);
    const KernelPair* e = b + parent.tap_pairs(k);
    const KernelPair* p = std::lower_bound(b, e, out0, [](const KernelPair& q, int32_t o) { return q.out < o; });
    while (p < e && p->in < in0) ++p;  // inputs ascend too: the rest all lie in the input slice
    first[static_cast<size_t>(k)] = p - parent.pairs.data();
    m->tap_begin[k + 1] = m->tap_begin[k] + (e - p);
  }
  m->pairs.resize(static_cast<size_t>(m->tap_begin[K]));
  parallel_ranges(pool, K, 1, [&](int64_t k0, int64_t k1, int) {
    for (int64_t k = k0; k < k1; ++k) {
      const KernelPair* s = parent.pairs.data() + first[static_cast<size_t>(k)];
      KernelPair* d = m->pairs.data() + m->tap_begin[k];
      for (int64_t i = 0, n = m->tap_begin[k + 1] - m->tap_begin[k]; i < n; ++i)
        d[i] = KernelPair{s[i].in - in0, s[i].out - out0};
    }
  });
  build_tiles(*m, opt.tile_rows, pool);
  return m;
}

std::unique_ptr<KernelMap> transpose_map(const KernelMap& fwd, const MapBuildOptions& opt, ThreadPool* pool) {
  auto m = std::make_unique<KernelMap>();
  m->volume = fwd.volume;
  m->n_in = fwd.n_out;
  m->n_out = fwd.n_in;
  m->in_order = fwd.out_order;
  m->out_order = fwd.in_order;
  m->tap_begin = fwd.tap_begin;
  m->pairs.resize(fwd.pairs.size());
  parallel_ranges(pool, fwd.num_pairs(), 65536, [&](int64_t b, int64_t e, int) {
    for (int64_t p = b; p < e; ++p) m->pairs[p] = KernelPair{fwd.pairs[p].out, fwd.pairs[p].in};
  });
  build_tiles(*m, opt.tile_rows, pool);
  return m;
}

}  // namespace

// ---------------------------------------------------------------- the manager
int CoordinateManager::add(int dim, std::vector<int32_t> coords, const Vec4i& stride,
                           const std::optional<Vec4i>& shape) {
  check_dim(dim);
  if (coords.size() % static_cast<size_t>(dim))
    throw std::invalid_argument("coordinate array size is not a multiple of the dimension");
  auto s = std::make_unique<CoordinateSet>();
  s->dim = dim;
  s->coords = std::move(coords);
  for (int d = 0; d < dim; ++d) {
    if (stride[d] < 1) throw std::invalid_argument("tensor strides must be >= 1");
    s->stride[d] = stride[d];
  }
  if (shape) {
    Vec4i sh{1, 1, 1, 1};
    for (int d = 0; d < dim; ++d) sh[d] = (*shape)[d];
    s->shape = sh;
  }
  const int64_t n = s->size();
  if (n > std::numeric_limits<int32_t>::max())
    throw std::invalid_argument("a coordinate set holds at most 2^31 - 1 sites");
  const CoordinateSet& cs = *s;
  std::vector<Divider> by_stride;
  for (int d = 0; d < dim; ++d) by_stride.emplace_back(cs.stride[d]);
  parallel_ranges(pool_, n, 65536, [&](int64_t b, int64_t e, int) {
    for (int64_t r = b; r < e; ++r) {
      const int32_t* c = cs.site(r);
      for (int d = 0; d < dim; ++d) {
        if (by_stride[d].mod(c[d]) != 0)
          throw std::invalid_argument("site " + site_string(c, dim) + " (row " + std::to_string(r) +
                                      ") is not a multiple of the tensor stride");
        if (cs.shape) {
          const int64_t cell = by_stride[d].div(c[d]);
          if (c[d] < 0 || cell >= (*cs.shape)[d])
            throw std::invalid_argument("site " + site_string(c, dim) + " (row " + std::to_string(r) +
                                        ") lies outside the bounded shape");
        }
      }
      pack(c, dim);  // throws std::out_of_range
    }
  });
  std::vector<int32_t> order;
  sort_sites(s->coords.data(), n, dim, order);
  for (int64_t p = 1; p < n; ++p)
    if (std::memcmp(s->site(order[p]), s->site(order[p - 1]), sizeof(int32_t) * dim) == 0) {
      const int32_t a = std::min(order[p], order[p - 1]), b = std::max(order[p], order[p - 1]);
      throw std::invalid_argument("duplicate site " + site_string(s->site(a), dim) + " (rows " + std::to_string(a) +
                                  " and " + std::to_string(b) + ")");
    }
  finish_set(*s, std::move(order));
  sets_.push_back(std::move(s));
  return static_cast<int>(sets_.size()) - 1;
}

const CoordinateSet& CoordinateManager::set(int id) const {
  if (id < 0 || id >= static_cast<int>(sets_.size()))
    throw std::out_of_range("no coordinate set " + std::to_string(id));
  return *sets_[id];
}

void CoordinateManager::clear() {
  maps_.clear();
  strided_.clear();
  slices_.clear();
  sets_.clear();
}

bool CoordinateManager::slice_of(int sub_id, int set_id) const {
  if (sub_id == set_id) return true;
  const CoordinateSet& sub = set(sub_id);
  const CoordinateSet& s = set(set_id);
  return root_of(sub_id) == root_of(set_id) && sub.t_min && (!s.t_min || *s.t_min <= *sub.t_min);
}

const KernelMap* CoordinateManager::superset_map(int in_id, int out_id, const Kernel& kernel,
                                                 const Vec4i& dilation) const {
  if (set(in_id).t_min == std::nullopt && set(out_id).t_min == std::nullopt) return nullptr;
  const KernelMap* best = nullptr;
  for (const auto& [k, m] : maps_) {
    const auto& [dir, in, out, kern, dil] = k;
    if (dir != 0 || !(kern == kernel) || dil != dilation || (in == in_id && out == out_id)) continue;
    if (slice_of(in_id, in) && slice_of(out_id, out) && (!best || m->num_pairs() < best->num_pairs())) best = m.get();
  }
  return best;
}

int CoordinateManager::root_of(int id) const {
  const int root = set(id).root;
  return root < 0 ? id : root;
}

int CoordinateManager::add_stacked(int current_id, const std::vector<PastSites>& past) {
  const CoordinateSet& cur = set(current_id);
  if (cur.dim != 4) throw std::invalid_argument("add_stacked needs a 4D coordinate set");
  size_t total = cur.coords.size();
  for (const PastSites& p : past) {
    if (!p.coords || p.coords->size() % 4) throw std::invalid_argument("add_stacked: past sites must be n x 4");
    if (cur.size() && p.t >= cur.lo[3]) throw std::invalid_argument("add_stacked: a past step is not before the current one");
    total += p.coords->size();
  }
  std::vector<int32_t> coords;
  coords.reserve(total);
  coords.insert(coords.end(), cur.coords.begin(), cur.coords.end());
  for (const PastSites& p : past) {
    const size_t begin = coords.size();
    coords.insert(coords.end(), p.coords->begin(), p.coords->end());
    for (size_t k = begin + 3; k < coords.size(); k += 4) coords[k] = p.t;
  }
  return add(4, std::move(coords), cur.stride);
}

int CoordinateManager::time_slice(int id, std::optional<int32_t> t_min) {
  const CoordinateSet& s = set(id);
  if (!t_min || (s.t_min && *t_min <= *s.t_min)) return id;
  if (s.dim != 4) throw std::invalid_argument("time_slice needs a 4D coordinate set");
  const int root_id = root_of(id);
  const CoordinateSet& root = set(root_id);
  if (root.size() == 0 || root.lo[3] >= *t_min) return root_id;
  const auto key = std::make_pair(root_id, *t_min);
  if (auto it = slices_.find(key); it != slices_.end()) return it->second;
  auto slice = std::make_unique<CoordinateSet>();
  slice->dim = 4;
  slice->stride = root.stride;
  slice->shape = root.shape;
  slice->root = root_id;
  slice->t_min = t_min;
  std::vector<int32_t> new_row(static_cast<size_t>(root.size()), -1);
  int32_t kept = 0;
  for (int64_t r = 0; r < root.size(); ++r) {
    const int32_t* c = root.site(r);
    if (c[3] < *t_min) continue;
    new_row[static_cast<size_t>(r)] = kept++;
    slice->coords.insert(slice->coords.end(), c, c + 4);
  }
  // The root's positions restricted to the kept rows are already sorted: no new sort.
  std::vector<int32_t> order;
  order.reserve(static_cast<size_t>(kept));
  for (const int32_t r : *root.order)
    if (new_row[static_cast<size_t>(r)] >= 0) order.push_back(new_row[static_cast<size_t>(r)]);
  finish_set(*slice, std::move(order));
  sets_.push_back(std::move(slice));
  const int slice_id = static_cast<int>(sets_.size()) - 1;
  slices_[key] = slice_id;
  return slice_id;
}

std::vector<int32_t> CoordinateManager::rows_within(int sub_id, int set_id) const {
  const CoordinateSet& sub = set(sub_id);
  const CoordinateSet& s = set(set_id);
  std::vector<int32_t> rows;
  rows.reserve(static_cast<size_t>(sub.size()));
  if (sub_id == set_id) {
    for (int64_t r = 0; r < s.size(); ++r) rows.push_back(static_cast<int32_t>(r));
    return rows;
  }
  if (root_of(sub_id) != root_of(set_id) || !sub.t_min || (s.t_min && *sub.t_min < *s.t_min))
    throw std::invalid_argument("rows_within: set " + std::to_string(sub_id) + " is no time slice of set " +
                                std::to_string(set_id));
  for (int64_t r = 0; r < s.size(); ++r)
    if (s.site(r)[3] >= *sub.t_min) rows.push_back(static_cast<int32_t>(r));
  return rows;
}

int CoordinateManager::strided_set(int in_id, const Kernel& kernel, const Vec4i& factor_in) {
  const CoordinateSet& src = set(in_id);
  const int dim = src.dim;
  if (kernel.dim != dim) throw std::invalid_argument("kernel and tensor dimensions differ");
  Vec4i factor{1, 1, 1, 1};
  for (int d = 0; d < dim; ++d) {
    if (factor_in[d] < 1) throw std::invalid_argument("stride factors must be >= 1");
    if (kernel.size[d] > 64) throw std::invalid_argument("kernel size > 64 per dimension");
    factor[d] = factor_in[d];
  }
  if (kernel.volume() > 65535) throw std::invalid_argument("kernel volume too large");
  const StridedKey skey{in_id, kernel, factor};
  if (auto it = strided_.find(skey); it != strided_.end()) return it->second;

  Vec4i out_stride{1, 1, 1, 1};
  std::optional<Vec4i> out_shape;
  for (int d = 0; d < dim; ++d) out_stride[d] = src.stride[d] * factor[d];
  if (src.shape) {
    Vec4i sh{1, 1, 1, 1};
    for (int d = 0; d < dim; ++d)
      sh[d] = static_cast<int32_t>(
          floor_div(int64_t((*src.shape)[d]) + 2 * kernel.pad[d] - kernel.size[d], factor[d]) + 1);
    out_shape = sh;
  }

  // Candidates in visiting order (input rows, then taps): with c = m · s, the candidate
  // c − (j − p) · s is a multiple of s · S iff (m + p − j) ≡ 0 (mod S); its cell is (m + p − j) / S.
  const int64_t n_in = src.size();
  std::vector<int32_t> cand_in, cand_coords;
  std::vector<uint16_t> cand_tap;
  // at most ceil(k / S) taps per dimension hit a multiple of the output stride: reserving that
  // bound (1 for MotionNet's k2 s2, 8 for the detector's 3D k3 s2) spares the regrowth copies
  int64_t per_site = 1;
  for (int d = 0; d < dim; ++d) per_site *= (kernel.size[d] + factor[d] - 1) / factor[d];
  cand_in.reserve(static_cast<size_t>(n_in * per_site));
  cand_tap.reserve(static_cast<size_t>(n_in * per_site));
  cand_coords.reserve(static_cast<size_t>(n_in * per_site) * dim);
  const int sx = kernel.size[0], sy = dim > 1 ? kernel.size[1] : 1, sz = dim > 2 ? kernel.size[2] : 1;
  std::vector<Divider> by_stride, by_factor;
  for (int d = 0; d < dim; ++d) {
    by_stride.emplace_back(src.stride[d]);
    by_factor.emplace_back(factor[d]);
  }
  for (int64_t r = 0; r < n_in; ++r) {
    const int32_t* c = src.site(r);
    int js[kMaxSparseDim][64];
    int nj[kMaxSparseDim];
    bool any = true;
    for (int d = 0; d < kMaxSparseDim; ++d) {
      nj[d] = 0;
      if (d >= dim) {
        js[d][nj[d]++] = 0;
        continue;
      }
      const int64_t m = by_stride[d].div(c[d]);  // exact: c is a multiple of the stride
      for (int j = 0; j < kernel.size[d]; ++j) {
        const int64_t num = m + kernel.pad[d] - j;
        if (by_factor[d].mod(num) != 0) continue;
        if (out_shape) {
          const int64_t cell = by_factor[d].div(num);
          if (cell < 0 || cell >= (*out_shape)[d]) continue;
        }
        js[d][nj[d]++] = j;
      }
      if (!nj[d]) any = false;
    }
    if (!any) continue;
    for (int a = 0; a < nj[3]; ++a)
      for (int b = 0; b < nj[2]; ++b)
        for (int e = 0; e < nj[1]; ++e)
          for (int f = 0; f < nj[0]; ++f) {
            const int j[kMaxSparseDim] = {js[0][f], js[1][e], js[2][b], js[3][a]};
            const int k = j[0] + sx * (j[1] + sy * (j[2] + sz * j[3]));
            for (int d = 0; d < dim; ++d) {
              const int64_t v = int64_t(c[d]) - int64_t(j[d] - kernel.pad[d]) * src.stride[d];
              if (v < -kCoordLimit || v > kCoordLimit)
                throw std::out_of_range("strided site of " + site_string(c, dim) +
                                        " outside the packable range: cannot pack it");
              cand_coords.push_back(static_cast<int32_t>(v));
            }
            cand_in.push_back(static_cast<int32_t>(r));
            cand_tap.push_back(static_cast<uint16_t>(k));
          }
  }
  const int64_t P = static_cast<int64_t>(cand_in.size());
  if (P > std::numeric_limits<int32_t>::max()) throw std::length_error("too many strided candidates");
  const Unique u = unique_first(cand_coords.data(), P, dim);

  auto out = std::make_unique<CoordinateSet>();
  out->dim = dim;
  out->stride = out_stride;
  out->shape = out_shape;
  const int64_t n_out = u.n_sites();
  out->coords.resize(static_cast<size_t>(n_out) * dim);
  for (int64_t s = 0; s < n_out; ++s)
    std::memcpy(out->coords.data() + s * dim, cand_coords.data() + int64_t(u.first_of_site[s]) * dim,
                sizeof(int32_t) * dim);
  finish_set(*out, u.site_of_run);  // the runs are the sorted positions

  // The forward map: candidates in sorted order are in ascending output position; a stable
  // counting sort by tap keeps that order inside every tap.
  const int K = kernel.volume();
  auto fwd = std::make_unique<KernelMap>();
  fwd->volume = K;
  fwd->n_in = n_in;
  fwd->n_out = n_out;
  fwd->in_order = src.order;
  fwd->out_order = out->order;
  fwd->tap_begin.assign(K + 1, 0);
  for (int64_t p = 0; p < P; ++p) ++fwd->tap_begin[cand_tap[p] + 1];
  for (int k = 0; k < K; ++k) fwd->tap_begin[k + 1] += fwd->tap_begin[k];
  std::vector<int64_t> pos(fwd->tap_begin.begin(), fwd->tap_begin.end() - 1);
  fwd->pairs.resize(static_cast<size_t>(P));
  for (int64_t i = 0; i < P; ++i) {
    const int32_t c = u.sorted[i];
    fwd->pairs[pos[cand_tap[c]]++] = KernelPair{src.rank[cand_in[c]], u.run_of_item[c]};
  }
  check_pair_counts(*fwd);
  build_tiles(*fwd, options_.tile_rows, pool_);

  sets_.push_back(std::move(out));
  const int out_id = static_cast<int>(sets_.size()) - 1;
  strided_[skey] = out_id;
  maps_[MapKey{0, in_id, out_id, kernel, src.stride}] = std::move(fwd);
  return out_id;
}

const KernelMap& CoordinateManager::kernel_map(int in_id, int out_id, const Kernel& kernel, const Vec4i& dilation_in) {
  const CoordinateSet& src = set(in_id);
  const CoordinateSet& dst = set(out_id);
  if (src.dim != dst.dim || kernel.dim != src.dim)
    throw std::invalid_argument("kernel map between sets/kernel of different dimensions");
  Vec4i dilation{1, 1, 1, 1};
  for (int d = 0; d < src.dim; ++d) dilation[d] = dilation_in[d];
  const MapKey key{0, in_id, out_id, kernel, dilation};
  if (auto it = maps_.find(key); it != maps_.end()) return *it->second;
  if (const KernelMap* parent = superset_map(in_id, out_id, kernel, dilation))
    return *(maps_[key] = cut_map(*parent, src, dst, options_, pool_));
  const bool mirror = in_id == out_id && kernel.symmetric() && options_.use_symmetry && kernel.volume() > 1;
  std::unique_ptr<KernelMap> m;
  if (options_.method == MapBuildOptions::Method::kMerge && offsets_stay_packable(dst, kernel, dilation, +1))
    m = build_merge(src, dst, kernel, dilation, +1, mirror, options_, pool_);
  else
    m = build_hash(src, dst, kernel, dilation, +1, mirror, options_, pool_);
  return *(maps_[key] = std::move(m));
}

const KernelMap& CoordinateManager::transposed_map(int in_id, int out_id, const Kernel& kernel) {
  const CoordinateSet& fine = set(out_id);
  const Vec4i dilation = fine.stride;
  const MapKey key{1, in_id, out_id, kernel, dilation};
  if (auto it = maps_.find(key); it != maps_.end()) return *it->second;
  const KernelMap& fwd = kernel_map(out_id, in_id, kernel, dilation);
  auto m = transpose_map(fwd, options_, pool_);
  return *(maps_[key] = std::move(m));
}

// ---------------------------------------------------------------- tensors
SparseTensor SparseTensor::from_coords(CoordinateManager& m, int dim, std::vector<int32_t> coords, FeatureMatrix feats,
                                       const Vec4i& stride, const std::optional<Vec4i>& shape) {
  const int64_t n = dim ? static_cast<int64_t>(coords.size()) / dim : 0;
  if (feats.rows() != n) throw std::invalid_argument("feature rows differ from the number of sites");
  const int id = m.add(dim, std::move(coords), stride, shape);
  return SparseTensor(&m, id, std::move(feats));
}

SparseTensor restrict_to(const SparseTensor& x, int set_id) {
  if (set_id == x.set_id) return x;
  const std::vector<int32_t> rows = x.manager->rows_within(set_id, x.set_id);
  FeatureMatrix f(static_cast<int64_t>(rows.size()), x.feats.cols());
  for (size_t i = 0; i < rows.size(); ++i) f.row(static_cast<int64_t>(i)) = x.feats.row(rows[i]);
  return SparseTensor(x.manager, set_id, std::move(f));
}

// ---------------------------------------------------------------- points <-> voxels
Voxelization voxelize(const int32_t* coords, int64_t n_points, int dim) {
  check_dim(dim);
  if (n_points > std::numeric_limits<int32_t>::max())
    throw std::invalid_argument("voxelize: at most 2^31 - 1 points");
  for (int64_t p = 0; p < n_points; ++p) pack(coords + p * dim, dim);  // throws std::out_of_range
  const Unique u = unique_first(coords, n_points, dim);
  Voxelization v;
  v.dim = dim;
  const int64_t n = u.n_sites();
  v.sites.resize(static_cast<size_t>(n) * dim);
  for (int64_t s = 0; s < n; ++s)
    std::memcpy(v.sites.data() + s * dim, coords + int64_t(u.first_of_site[s]) * dim, sizeof(int32_t) * dim);
  v.point_to_site.resize(static_cast<size_t>(n_points));
  for (int64_t p = 0; p < n_points; ++p) v.point_to_site[p] = u.site_of_run[u.run_of_item[p]];
  return v;
}

FeatureMatrix mean_of_first(const FeatureMatrix& point_feats, const std::vector<int32_t>& point_to_site,
                            int64_t n_sites, int max_points) {
  if (static_cast<int64_t>(point_to_site.size()) != point_feats.rows())
    throw std::invalid_argument("mean_of_first: one site index per point expected");
  const int64_t C = point_feats.cols();
  FeatureMatrix sums = FeatureMatrix::Zero(n_sites, C);
  std::vector<int32_t> used(static_cast<size_t>(n_sites), 0);
  for (int64_t p = 0; p < point_feats.rows(); ++p) {
    const int32_t s = point_to_site[p];
    if (s < 0) continue;
    if (s >= n_sites) throw std::out_of_range("mean_of_first: site index out of range");
    if (used[s] >= max_points) continue;
    ++used[s];
    for (int64_t c = 0; c < C; ++c) sums(s, c) += point_feats(p, c);
  }
  for (int64_t s = 0; s < n_sites; ++s) {
    const float u = static_cast<float>(std::max(used[s], 1));
    for (int64_t c = 0; c < C; ++c) sums(s, c) /= u;
  }
  return sums;
}

}  // namespace insmos
