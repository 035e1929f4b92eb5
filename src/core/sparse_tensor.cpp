// Coordinate sets, their hash, strided output sites and kernel maps (docs/SPARSE_CONV.md).
#include "insmos/sparse_tensor.hpp"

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

// ---------------------------------------------------------------- map building helpers
namespace {

/// Tile index of a map whose taps are sorted by output row.
void build_tiles(KernelMap& m, int tile_rows, ThreadPool* pool) {
  m.tile_rows = std::max(1, tile_rows);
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

/// dst = the pairs of src swapped (in <-> out) and sorted by their new output row; rows of the
/// new output side are < n_new_out and distinct within src (one tap's pairs).
void swap_sorted(const KernelPair* src, int64_t n, KernelPair* dst, int64_t n_new_out, std::vector<int32_t>& place) {
  if (n == 0) return;
  if (n * 16 < n_new_out) {
    for (int64_t p = 0; p < n; ++p) dst[p] = KernelPair{src[p].out, src[p].in};
    std::sort(dst, dst + n, [](const KernelPair& a, const KernelPair& b) { return a.out < b.out; });
    return;
  }
  place.assign(static_cast<size_t>(n_new_out), -1);
  for (int64_t p = 0; p < n; ++p) place[src[p].in] = src[p].out;
  int64_t w = 0;
  for (int64_t r = 0; r < n_new_out; ++r)
    if (place[r] >= 0) dst[w++] = KernelPair{place[r], static_cast<int32_t>(r)};
}

struct TapQuery {
  int tap;         // tap index in the kernel
  int64_t delta;   // key difference (valid on the fast path)
  Vec4i off;       // coordinate offset
};

/// Queries out-site + sign · off_k in `src` for the given taps; returns per-chunk pair lists.
/// chunk_counts[c * n_q + q] = pairs of query q in chunk c; chunk_pairs[c] sorted by query, then row.
void query_pairs(const CoordinateSet& src, const CoordinateSet& dst, const std::vector<TapQuery>& queries,
                 const MapBuildOptions& opt, ThreadPool* pool, std::vector<std::vector<KernelPair>>& chunk_pairs,
                 std::vector<int64_t>& chunk_counts) {
  const int dim = dst.dim;
  const int64_t n_out = dst.size();
  const int nq = static_cast<int>(queries.size());
  const int64_t chunk = std::max(1, opt.chunk_rows);
  const int64_t n_chunks = (n_out + chunk - 1) / chunk;
  chunk_pairs.assign(static_cast<size_t>(n_chunks), {});
  chunk_counts.assign(static_cast<size_t>(n_chunks * nq), 0);
  if (n_out == 0 || nq == 0 || src.size() == 0) return;

  // Fast path: every query of every site stays packable, so key(c + off) = key(c) + delta.
  bool fast = true;
  for (const TapQuery& q : queries)
    for (int d = 0; d < dim; ++d) {
      const int64_t lo = int64_t(dst.lo[d]) + q.off[d], hi = int64_t(dst.hi[d]) + q.off[d];
      if (lo < -kCoordLimit || hi > kCoordLimit) fast = false;
    }

  std::vector<std::vector<uint32_t>> scratch_q(pool_size(pool));    // query index per hit
  std::vector<std::vector<KernelPair>> scratch_p(pool_size(pool));  // pair per hit
  const CoordHash& hash = src.hash;

  parallel_ranges(pool, n_out, chunk, [&](int64_t b, int64_t e, int worker) {
    auto& hq = scratch_q[worker];
    auto& hp = scratch_p[worker];
    hq.clear();
    hp.clear();
    int64_t* counts = chunk_counts.data() + (b / chunk) * nq;
    uint64_t keys[2][256];
    const bool batched = fast && nq <= 256;
    auto site_keys = [&](int64_t o, uint64_t* out_keys) {
      const uint64_t base = pack_unchecked(dst.site(o), dim);
      for (int q = 0; q < nq; ++q) {
        out_keys[q] = base + static_cast<uint64_t>(queries[q].delta);
        if (opt.prefetch) hash.prefetch(out_keys[q]);
      }
    };
    if (batched) site_keys(b, keys[0]);
    for (int64_t o = b; o < e; ++o) {
      if (batched) {
        const uint64_t* cur = keys[(o - b) & 1];
        if (o + 1 < e) site_keys(o + 1, keys[(o + 1 - b) & 1]);  // prefetch the next site
        for (int q = 0; q < nq; ++q) {
          const int32_t i = hash.find(cur[q]);
          if (i >= 0) {
            hq.push_back(static_cast<uint32_t>(q));
            hp.push_back(KernelPair{i, static_cast<int32_t>(o)});
          }
        }
      } else {
        const int32_t* c = dst.site(o);
        for (int q = 0; q < nq; ++q) {
          int32_t s[kMaxSparseDim];
          for (int d = 0; d < dim; ++d) {
            const int64_t v = int64_t(c[d]) + queries[q].off[d];
            s[d] = static_cast<int32_t>(std::clamp<int64_t>(v, -kCoordLimit - 1, kCoordLimit + 1));
          }
          const int32_t i = src.find(s);
          if (i >= 0) {
            hq.push_back(static_cast<uint32_t>(q));
            hp.push_back(KernelPair{i, static_cast<int32_t>(o)});
          }
        }
      }
    }
    // counting sort by query (stable: rows stay ascending)
    for (uint32_t q : hq) ++counts[q];
    std::vector<int64_t> start(static_cast<size_t>(nq) + 1, 0);
    for (int q = 0; q < nq; ++q) start[q + 1] = start[q] + counts[q];
    auto& outp = chunk_pairs[b / chunk];
    outp.resize(hp.size());
    for (size_t h = 0; h < hp.size(); ++h) outp[start[hq[h]]++] = hp[h];
  });
}

std::vector<TapQuery> make_queries(const Kernel& kernel, const Vec4i& dilation, int sign, int dim,
                                   const std::vector<int>& taps) {
  std::vector<TapQuery> qs;
  qs.reserve(taps.size());
  for (int k : taps) {
    TapQuery q;
    q.tap = k;
    q.off = Vec4i{0, 0, 0, 0};
    const Vec4i t = kernel.tap(k);
    int64_t delta = 0;
    for (int d = 0; d < dim; ++d) {
      q.off[d] = sign * t[d] * dilation[d];
      delta += static_cast<int64_t>(q.off[d]) * (int64_t(1) << (kCoordBits * d));
    }
    q.delta = delta;
    qs.push_back(q);
  }
  return qs;
}

/// Copies the per-chunk query results into the map's tap lists. tap_of_query[q] = tap index.
void scatter_chunks(KernelMap& m, const std::vector<std::vector<KernelPair>>& chunk_pairs,
                    const std::vector<int64_t>& chunk_counts, const std::vector<int>& tap_of_query,
                    ThreadPool* pool) {
  const int nq = static_cast<int>(tap_of_query.size());
  const int64_t n_chunks = static_cast<int64_t>(chunk_pairs.size());
  // destination of (chunk, query)
  std::vector<int64_t> dest(static_cast<size_t>(n_chunks * nq));
  for (int q = 0; q < nq; ++q) {
    int64_t run = m.tap_begin[tap_of_query[q]];
    for (int64_t c = 0; c < n_chunks; ++c) {
      dest[c * nq + q] = run;
      run += chunk_counts[c * nq + q];
    }
  }
  parallel_ranges(pool, n_chunks, 1, [&](int64_t c0, int64_t c1, int) {
    for (int64_t c = c0; c < c1; ++c) {
      const KernelPair* src = chunk_pairs[c].data();
      for (int q = 0; q < nq; ++q) {
        const int64_t n = chunk_counts[c * nq + q];
        std::copy(src, src + n, m.pairs.data() + dest[c * nq + q]);
        src += n;
      }
    }
  });
}

void check_pair_counts(const KernelMap& m) {
  for (int k = 0; k < m.volume; ++k)
    if (m.tap_pairs(k) > std::numeric_limits<int32_t>::max())
      throw std::length_error("kernel map tap with more than 2^31 - 1 pairs");
}

/// General map: for every output site and tap, query o + sign · off_k in the input set.
std::unique_ptr<KernelMap> build_query_map(const CoordinateSet& src, const CoordinateSet& dst, const Kernel& kernel,
                                           const Vec4i& dilation, int sign, const MapBuildOptions& opt,
                                           ThreadPool* pool) {
  auto m = std::make_unique<KernelMap>();
  const int K = kernel.volume();
  m->volume = K;
  m->n_in = src.size();
  m->n_out = dst.size();
  std::vector<int> taps(K);
  std::iota(taps.begin(), taps.end(), 0);
  const auto queries = make_queries(kernel, dilation, sign, dst.dim, taps);
  std::vector<std::vector<KernelPair>> chunk_pairs;
  std::vector<int64_t> chunk_counts;
  query_pairs(src, dst, queries, opt, pool, chunk_pairs, chunk_counts);
  m->tap_begin.assign(K + 1, 0);
  const int64_t n_chunks = static_cast<int64_t>(chunk_pairs.size());
  for (int k = 0; k < K; ++k) {
    int64_t n = 0;
    for (int64_t c = 0; c < n_chunks; ++c) n += chunk_counts[c * K + k];
    m->tap_begin[k + 1] = m->tap_begin[k] + n;
  }
  m->pairs.resize(static_cast<size_t>(m->tap_begin[K]));
  scatter_chunks(*m, chunk_pairs, chunk_counts, taps, pool);
  check_pair_counts(*m);
  build_tiles(*m, opt.tile_rows, pool);
  return m;
}

/// Submanifold map of a symmetric kernel: query taps k < K/2, the centre is the identity and
/// tap K − 1 − k is tap k transposed.
std::unique_ptr<KernelMap> build_symmetric_map(const CoordinateSet& s, const Kernel& kernel, const Vec4i& dilation,
                                               const MapBuildOptions& opt, ThreadPool* pool) {
  auto m = std::make_unique<KernelMap>();
  const int K = kernel.volume();
  const int half = K / 2;  // K is odd
  m->volume = K;
  m->n_in = m->n_out = s.size();
  const int64_t n = s.size();
  std::vector<int> taps(half);
  std::iota(taps.begin(), taps.end(), 0);
  const auto queries = make_queries(kernel, dilation, +1, s.dim, taps);
  std::vector<std::vector<KernelPair>> chunk_pairs;
  std::vector<int64_t> chunk_counts;
  query_pairs(s, s, queries, opt, pool, chunk_pairs, chunk_counts);
  const int64_t n_chunks = static_cast<int64_t>(chunk_pairs.size());
  std::vector<int64_t> count(K, 0);
  for (int k = 0; k < half; ++k) {
    for (int64_t c = 0; c < n_chunks; ++c) count[k] += chunk_counts[c * half + k];
    count[K - 1 - k] = count[k];
  }
  count[half] = n;
  m->tap_begin.assign(K + 1, 0);
  for (int k = 0; k < K; ++k) m->tap_begin[k + 1] = m->tap_begin[k] + count[k];
  m->pairs.resize(static_cast<size_t>(m->tap_begin[K]));
  scatter_chunks(*m, chunk_pairs, chunk_counts, taps, pool);
  chunk_pairs.clear();
  chunk_pairs.shrink_to_fit();
  // centre: identity
  KernelPair* centre = m->pairs.data() + m->tap_begin[half];
  parallel_ranges(pool, n, 65536, [&](int64_t b, int64_t e, int) {
    for (int64_t r = b; r < e; ++r) centre[r] = KernelPair{static_cast<int32_t>(r), static_cast<int32_t>(r)};
  });
  // mirrors
  std::vector<std::vector<int32_t>> place(pool_size(pool));
  parallel_ranges(pool, half, 1, [&](int64_t k0, int64_t k1, int worker) {
    for (int64_t k = k0; k < k1; ++k)
      swap_sorted(m->tap(static_cast<int>(k)), count[k], m->pairs.data() + m->tap_begin[K - 1 - k], n, place[worker]);
  });
  check_pair_counts(*m);
  build_tiles(*m, opt.tile_rows, pool);
  return m;
}

/// The transpose of `fwd` (n_in and n_out swapped, every tap swapped and sorted by new output).
std::unique_ptr<KernelMap> transpose_map(const KernelMap& fwd, const MapBuildOptions& opt, ThreadPool* pool) {
  auto m = std::make_unique<KernelMap>();
  m->volume = fwd.volume;
  m->n_in = fwd.n_out;
  m->n_out = fwd.n_in;
  m->tap_begin = fwd.tap_begin;
  m->pairs.resize(fwd.pairs.size());
  std::vector<std::vector<int32_t>> place(pool_size(pool));
  parallel_ranges(pool, fwd.volume, 1, [&](int64_t k0, int64_t k1, int worker) {
    for (int64_t k = k0; k < k1; ++k)
      swap_sorted(fwd.tap(static_cast<int>(k)), fwd.tap_pairs(static_cast<int>(k)),
                  m->pairs.data() + m->tap_begin[k], m->n_out, place[worker]);
  });
  build_tiles(*m, opt.tile_rows, pool);
  return m;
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
  std::vector<uint64_t> keys(static_cast<size_t>(n));
  const CoordinateSet& cs = *s;
  parallel_ranges(pool_, n, 65536, [&](int64_t b, int64_t e, int) {
    for (int64_t r = b; r < e; ++r) {
      const int32_t* c = cs.site(r);
      for (int d = 0; d < dim; ++d) {
        if (floor_mod(c[d], cs.stride[d]) != 0)
          throw std::invalid_argument("site " + site_string(c, dim) + " (row " + std::to_string(r) +
                                      ") is not a multiple of the tensor stride");
        if (cs.shape) {
          const int64_t cell = c[d] / cs.stride[d];
          if (cell < 0 || cell >= (*cs.shape)[d])
            throw std::invalid_argument("site " + site_string(c, dim) + " (row " + std::to_string(r) +
                                        ") lies outside the bounded shape");
        }
      }
      keys[r] = pack(c, dim);
    }
  });
  try {
    s->hash.build(keys.data(), n, pool_);
  } catch (const std::invalid_argument&) {
    // name the duplicate site
    CoordHash h;
    for (int64_t r = 0; r < n; ++r)
      if (h.insert(keys[r], static_cast<int32_t>(r)) != r)
        throw std::invalid_argument("duplicate site " + site_string(s->site(r), dim) + " (rows " +
                                    std::to_string(h.find(keys[r])) + " and " + std::to_string(r) + ")");
    throw;
  }
  compute_bbox(*s);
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
  sets_.clear();
}

int CoordinateManager::strided_set(int in_id, const Kernel& kernel_in, const Vec4i& factor_in) {
  const CoordinateSet& src = set(in_id);
  const int dim = src.dim;
  if (kernel_in.dim != dim) throw std::invalid_argument("kernel and tensor dimensions differ");
  Vec4i factor{1, 1, 1, 1};
  for (int d = 0; d < dim; ++d) {
    if (factor_in[d] < 1) throw std::invalid_argument("stride factors must be >= 1");
    factor[d] = factor_in[d];
  }
  const Kernel& kernel = kernel_in;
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

  // Valid taps per dimension and residue: with c = m · s, the candidate c − (j − p) · s is a
  // multiple of s · S iff (m + p − j) ≡ 0 (mod S); its cell is (m + p − j) / S.
  const int64_t n_in = src.size();
  const int K = kernel.volume();
  auto out = std::make_unique<CoordinateSet>();
  out->dim = dim;
  out->stride = out_stride;
  out->shape = out_shape;
  CoordHash& hash = out->hash;
  int max_per_row = 1;
  for (int d = 0; d < dim; ++d) max_per_row *= (kernel.size[d] + factor[d] - 1) / factor[d];
  hash.reserve(std::min<int64_t>(n_in * max_per_row, std::max<int64_t>(n_in, 1) * 4));

  // candidates in visiting order: (input row, tap, output row)
  std::vector<int32_t> cand_in, cand_out;
  std::vector<uint16_t> cand_tap;
  if (K > 65535) throw std::invalid_argument("kernel volume too large");
  cand_in.reserve(static_cast<size_t>(n_in));
  cand_out.reserve(static_cast<size_t>(n_in));
  cand_tap.reserve(static_cast<size_t>(n_in));
  int32_t n_out = 0;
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
      const int64_t m = c[d] / src.stride[d];
      for (int j = 0; j < kernel.size[d] && nj[d] < 64; ++j) {
        const int64_t num = m + kernel.pad[d] - j;
        if (floor_mod(num, factor[d]) != 0) continue;
        if (out_shape) {
          const int64_t cell = floor_div(num, factor[d]);
          if (cell < 0 || cell >= (*out_shape)[d]) continue;
        }
        js[d][nj[d]++] = j;
      }
      if (kernel.size[d] > 64) throw std::invalid_argument("kernel size > 64 per dimension");
      if (!nj[d]) any = false;
    }
    if (!any) continue;
    const int sx = kernel.size[0], sy = dim > 1 ? kernel.size[1] : 1, sz = dim > 2 ? kernel.size[2] : 1;
    for (int a = 0; a < nj[3]; ++a)
      for (int b = 0; b < nj[2]; ++b)
        for (int e = 0; e < nj[1]; ++e)
          for (int f = 0; f < nj[0]; ++f) {
            const int j[kMaxSparseDim] = {js[0][f], js[1][e], js[2][b], js[3][a]};
            const int k = j[0] + sx * (j[1] + sy * (j[2] + sz * j[3]));
            int32_t o[kMaxSparseDim];
            for (int d = 0; d < dim; ++d) {
              const int64_t v = int64_t(c[d]) - int64_t(j[d] - kernel.pad[d]) * src.stride[d];
              if (v < -kCoordLimit || v > kCoordLimit)
                throw std::out_of_range("strided site of " + site_string(c, dim) +
                                        " outside the packable range: cannot pack it");
              o[d] = static_cast<int32_t>(v);
            }
            const int32_t row = hash.insert(pack_unchecked(o, dim), n_out);
            if (row == n_out) {
              out->coords.insert(out->coords.end(), o, o + dim);
              ++n_out;
            }
            cand_in.push_back(static_cast<int32_t>(r));
            cand_out.push_back(row);
            cand_tap.push_back(static_cast<uint16_t>(k));
          }
  }
  compute_bbox(*out);

  // The forward map: tap k's pairs (in = r, out = row) sorted by output row. Counting sort of the
  // candidates by output row, then (stably) by tap.
  auto fwd = std::make_unique<KernelMap>();
  fwd->volume = K;
  fwd->n_in = n_in;
  fwd->n_out = n_out;
  const int64_t P = static_cast<int64_t>(cand_in.size());
  {
    std::vector<int64_t> by_row(static_cast<size_t>(n_out) + 1, 0);
    for (int64_t p = 0; p < P; ++p) ++by_row[cand_out[p] + 1];
    for (int64_t r = 0; r < n_out; ++r) by_row[r + 1] += by_row[r];
    std::vector<int64_t> order(static_cast<size_t>(P));
    for (int64_t p = 0; p < P; ++p) order[by_row[cand_out[p]]++] = p;
    fwd->tap_begin.assign(K + 1, 0);
    for (int64_t p = 0; p < P; ++p) ++fwd->tap_begin[cand_tap[p] + 1];
    for (int k = 0; k < K; ++k) fwd->tap_begin[k + 1] += fwd->tap_begin[k];
    std::vector<int64_t> pos(fwd->tap_begin.begin(), fwd->tap_begin.end() - 1);
    fwd->pairs.resize(static_cast<size_t>(P));
    for (int64_t q = 0; q < P; ++q) {
      const int64_t p = order[q];
      fwd->pairs[pos[cand_tap[p]]++] = KernelPair{cand_in[p], cand_out[p]};
    }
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
  std::unique_ptr<KernelMap> m;
  if (in_id == out_id && kernel.symmetric() && options_.use_symmetry && kernel.volume() > 1)
    m = build_symmetric_map(src, kernel, dilation, options_, pool_);
  else
    m = build_query_map(src, dst, kernel, dilation, +1, options_, pool_);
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

// ---------------------------------------------------------------- points <-> voxels
Voxelization voxelize(const int32_t* coords, int64_t n_points, int dim) {
  check_dim(dim);
  if (n_points > std::numeric_limits<int32_t>::max())
    throw std::invalid_argument("voxelize: at most 2^31 - 1 points");
  Voxelization v;
  v.dim = dim;
  v.point_to_site.resize(static_cast<size_t>(n_points));
  CoordHash hash;
  hash.reserve(std::min<int64_t>(n_points, 1 << 16));
  int32_t n_sites = 0;
  for (int64_t p = 0; p < n_points; ++p) {
    const int32_t* c = coords + p * dim;
    const int32_t row = hash.insert(pack(c, dim), n_sites);
    if (row == n_sites) {
      v.sites.insert(v.sites.end(), c, c + dim);
      ++n_sites;
    }
    v.point_to_site[p] = row;
  }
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
