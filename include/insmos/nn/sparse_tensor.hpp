// Sparse tensors, coordinate sets, their hash and their kernel maps (docs/SPARSE_CONV.md, the
// C++ counterpart of training/insmos_train/sparse.py). ROS-free.
//
// A forward pass owns one CoordinateManager. Every coordinate set (the sites of a tensor) is
// added to it once and gets an integer id; strided convolutions create their output sets through
// it, and every kernel map (the pairs of input/output sites per tap) is built once per
// (input set, output set, kernel, dilation, direction) and then reused by every layer.
// Sets are radix-sorted once; maps are built by merging sorted keys (docs/KERNELS.md explains
// why that beat probing the hash, which remains for lookups and as an alternative builder).
//
// Layout and limits:
//  * coordinates are int32, D = 3 (x, y, z) or 4 (x, y, z, t) per site, row-major, in units of
//    the finest grid; a set has a tensor stride per dimension and, optionally, a bounded shape
//    (grid size in units of its stride);
//  * a site packs into a 64-bit key with 16 bits per dimension: every coordinate must satisfy
//    |c| <= kCoordLimit (32767); anything else is rejected with std::out_of_range;
//  * a set holds at most 2^31 − 1 sites, a kernel map at most 2^31 − 1 pairs per tap.
#pragma once

#include <Eigen/Core>

#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

#include "insmos/nn/thread_pool.hpp"

namespace insmos {

constexpr int kMaxSparseDim = 4;
/// Per-dimension integers (coordinates, strides, kernel sizes); entries past the dimension are
/// ignored (strides and kernel sizes conventionally 1 there).
using Vec4i = std::array<int32_t, kMaxSparseDim>;

/// Features: one row per site, row-major (rows = sites, columns = channels).
using FeatureMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// ---------------------------------------------------------------- coordinate packing
constexpr int kCoordBits = 16;
constexpr int32_t kCoordLimit = (1 << (kCoordBits - 1)) - 1;  // 32767; -32768 is not packable

/// True when every coordinate of the site fits the key (|c| <= kCoordLimit).
inline bool packable(const int32_t* c, int dim) {
  for (int d = 0; d < dim; ++d)
    if (c[d] < -kCoordLimit || c[d] > kCoordLimit) return false;
  return true;
}

/// Key of a packable site: field d = c[d] + 2^15 in bits [16 d, 16 d + 16). Never 0.
inline uint64_t pack_unchecked(const int32_t* c, int dim) {
  uint64_t key = 0;
  for (int d = 0; d < dim; ++d)
    key |= static_cast<uint64_t>(static_cast<uint32_t>(c[d] + (1 << (kCoordBits - 1)))) << (kCoordBits * d);
  return key;
}

/// Key of a site; throws std::out_of_range when a coordinate cannot be packed.
uint64_t pack(const int32_t* c, int dim);

/// Inverse of pack.
void unpack(uint64_t key, int dim, int32_t* c);

// ---------------------------------------------------------------- the hash
/// Open-addressing hash of packed keys -> int32 row: linear probing, power-of-two capacity, load
/// <= 0.5, Fibonacci (multiplicative) hashing, 16-byte slots {key, row}. Key 0 marks an empty slot
/// (pack never produces it).
class CoordHash {
 public:
  CoordHash() = default;

  /// Table of n distinct keys, key[i] -> i. Multi-threaded with `pool`; throws
  /// std::invalid_argument on a duplicate key.
  void build(const uint64_t* keys, int64_t n, ThreadPool* pool = nullptr);
  /// Empty table with room for n keys (for insert()).
  void reserve(int64_t n);
  /// Inserts key -> value when absent (the table must have room: reserve()); returns the value
  /// stored for the key (the existing one when it was there).
  int32_t insert(uint64_t key, int32_t value);

  /// Row of a key, −1 when absent.
  int32_t find(uint64_t key) const {
    if (slots_.empty()) return -1;
    uint64_t i = slot_of(key);
    for (;;) {
      const Slot& s = slots_[i];
      if (s.key == key) return s.value;
      if (s.key == 0) return -1;
      i = (i + 1) & mask_;
    }
  }
  void prefetch(uint64_t key) const {
    if (!slots_.empty()) __builtin_prefetch(&slots_[slot_of(key)]);
  }

  int64_t size() const { return size_; }
  int64_t capacity() const { return static_cast<int64_t>(slots_.size()); }

 private:
  struct Slot {
    uint64_t key;
    int32_t value;
    int32_t unused;
  };
  uint64_t slot_of(uint64_t key) const { return (key * 0x9E3779B97F4A7C15ull) >> shift_; }
  void allocate(int64_t n);

  std::vector<Slot> slots_;
  uint64_t mask_ = 0;
  int shift_ = 64;
  int64_t size_ = 0;
};

// ---------------------------------------------------------------- kernels
/// Kernel size and pad per dimension. Tap j in [0, k) of a dimension has the offset
/// (j − pad) · dilation; taps are numbered with x fastest: k = j_x + k_x (j_y + k_y (j_z + k_z j_t)).
struct Kernel {
  int dim = 0;
  Vec4i size{1, 1, 1, 1};
  Vec4i pad{0, 0, 0, 0};

  /// Default pads: odd sizes centred ((k − 1) / 2), even sizes 0.
  static Kernel make(int dim, const Vec4i& size);
  static Kernel make(int dim, const Vec4i& size, const Vec4i& pad);
  /// The same size k in every dimension, default pads.
  static Kernel cube(int dim, int k);

  int volume() const;
  /// Offsets of tap k in units of the dilation.
  Vec4i tap(int k) const;
  /// True when tap K − 1 − k is the mirror (−offset) of tap k for every k (odd centred sizes).
  bool symmetric() const;

  bool operator==(const Kernel& o) const { return dim == o.dim && size == o.size && pad == o.pad; }
  bool operator<(const Kernel& o) const {
    return std::tie(dim, size, pad) < std::tie(o.dim, o.size, o.pad);
  }
};

// ---------------------------------------------------------------- coordinate sets
/// The sites of a tensor. Besides the sites in their row order (the order the semantics define),
/// a set keeps them sorted by (t, z, y, x) (its "positions"): kernel maps are built by merging
/// sorted key arrays and stored in positions, which keeps every tap's pairs monotone in both
/// rows and makes output tiles spatially compact. The hash is built on the first find().
struct CoordinateSet {
  int dim = 0;
  std::vector<int32_t> coords;  // size() × dim, row-major
  Vec4i stride{1, 1, 1, 1};
  std::optional<Vec4i> shape;  // bounded grid size in units of the stride
  Vec4i lo{0, 0, 0, 0}, hi{0, 0, 0, 0};  // bounding box of the coordinates (when non-empty)
  std::vector<uint64_t> sorted_keys;  // packed keys in ascending order (position order)
  std::shared_ptr<const std::vector<int32_t>> order;  // position -> row
  std::vector<int32_t> rank;                          // row -> position
  // x-runs in position order: run r holds the sites whose keys share row_keys[r] = key >> 16
  // (same y, z, t), at positions [row_begin[r], row_begin[r + 1]).
  std::vector<uint64_t> row_keys;
  std::vector<int32_t> row_begin;
  // A time slice (CoordinateManager::time_slice) holds the sites of set `root` whose time (the
  // last coordinate of a 4D set) is >= *t_min, in root's row order; any other set is its own root
  // (root −1, no t_min). Time is the keys' most significant field, so a slice's positions are a
  // suffix of its root's (and of any larger slice's) positions.
  int root = -1;
  std::optional<int32_t> t_min;

  int64_t size() const { return dim ? static_cast<int64_t>(coords.size()) / dim : 0; }
  const int32_t* site(int64_t row) const { return coords.data() + row * dim; }
  /// Row of a site, −1 when absent (or not packable). Thread-safe.
  int32_t find(const int32_t* c) const { return packable(c, dim) ? hash().find(pack_unchecked(c, dim)) : -1; }
  /// key -> row hash of the set, built on first use (thread-safe).
  const CoordHash& hash() const;

 private:
  mutable std::once_flag hash_once_;
  mutable CoordHash hash_;
};

// ---------------------------------------------------------------- kernel maps
/// One pair of a kernel map, in positions (see CoordinateSet): in = position in the input set,
/// out = position in the output set.
struct KernelPair {
  int32_t in;
  int32_t out;
};

/// The pairs of a convolution, out[o] += in[i] · W[k] for (i, o) in tap k: one contiguous
/// int32 pair list, tap-major (CSR over taps), in set positions (in_order / out_order map them
/// to rows); inside a tap the pairs are sorted by output position (each output appears at most
/// once per tap, and the input positions increase too). Output positions are also cut into
/// tiles of `tile_rows`; tile_begin[t · volume + k] is the first pair of tap k whose output
/// position is >= t · tile_rows (t in [0, num_tiles()]), so a tile's pairs of a tap are one
/// contiguous range.
struct KernelMap {
  int volume = 0;
  int64_t n_in = 0, n_out = 0;
  std::vector<int64_t> tap_begin;  // volume + 1
  std::vector<KernelPair> pairs;
  int tile_rows = 0;
  std::vector<int64_t> tile_begin;  // (num_tiles() + 1) × volume
  std::shared_ptr<const std::vector<int32_t>> in_order, out_order;  // position -> row

  int64_t num_pairs() const { return static_cast<int64_t>(pairs.size()); }
  int64_t tap_pairs(int k) const { return tap_begin[k + 1] - tap_begin[k]; }
  const KernelPair* tap(int k) const { return pairs.data() + tap_begin[k]; }
  int64_t num_tiles() const { return tile_rows ? (n_out + tile_rows - 1) / tile_rows : 0; }
  /// Approximate memory held, in bytes.
  int64_t bytes() const;
};

/// How kernel maps are built (exposed for the benchmark and the tests; defaults are the fastest).
struct MapBuildOptions {
  enum class Method { kMerge, kHash };
  /// kMerge: merge the sorted key arrays (one forward-only pass per (y, z, t) offset of the
  /// kernel); kHash: probe the input set's hash for every output site and tap. Both give the
  /// same map; kHash is also the fallback where offsets could leave the packable range.
  Method method = Method::kMerge;
  bool use_symmetry = true;  // submanifold maps: build half the taps, mirror the rest
  bool prefetch = true;      // kHash: software-prefetch the hash slots of the next site
  int tile_rows = 256;       // output positions per tile (see KernelMap), rounded up to a power of two
  int chunk_rows = 4096;     // output positions per build task
};

// ---------------------------------------------------------------- the manager
/// Owns the coordinate sets of one forward pass and caches their kernel maps. Not thread-safe:
/// call it from one thread (its work is multi-threaded on the pool). References returned stay
/// valid until clear() or destruction.
class CoordinateManager {
 public:
  explicit CoordinateManager(ThreadPool* pool = nullptr) : pool_(pool) {}

  ThreadPool* pool() const { return pool_; }
  void set_pool(ThreadPool* pool) { pool_ = pool; }
  const MapBuildOptions& options() const { return options_; }
  void set_options(const MapBuildOptions& o) { options_ = o; }

  /// Adds a set of distinct sites (coords: n × dim) and sorts it. Throws std::invalid_argument on duplicates,
  /// coordinates that are not multiples of the stride or lie outside the bounded shape, and
  /// std::out_of_range on coordinates that cannot be packed.
  int add(int dim, std::vector<int32_t> coords, const Vec4i& stride,
          const std::optional<Vec4i>& shape = std::nullopt);
  const CoordinateSet& set(int id) const;
  int num_sets() const { return static_cast<int>(sets_.size()); }

  /// Output set of a strided convolution of set `in_id` with `kernel` and stride factor `factor`
  /// (docs/SPARSE_CONV.md: sites in first-appearance order over input rows, then taps; bounded
  /// shape (n + 2p − k) / S + 1). Created once per (input, kernel, factor); its kernel map (dilation
  /// = the input stride) is built and cached at the same time.
  int strided_set(int in_id, const Kernel& kernel, const Vec4i& factor);

  /// Pairs for out[o] += in[o + off_k] · W[k], off_k = tap_k · dilation.
  const KernelMap& kernel_map(int in_id, int out_id, const Kernel& kernel, const Vec4i& dilation);
  /// The submanifold map of a set (dilation = its stride).
  const KernelMap& submanifold_map(int id, const Kernel& kernel) {
    return kernel_map(id, id, kernel, set(id).stride);
  }
  /// Pairs for out[f] += in[f − off_k] · W[k], off_k = tap_k · (stride of out_id): the transpose
  /// of kernel_map(out_id, in_id, kernel, stride of out_id), from which it is derived.
  const KernelMap& transposed_map(int in_id, int out_id, const Kernel& kernel);

  /// One earlier step of a streamed 4D tensor (a causal conv computed step by step, its past
  /// steps' features kept): its sites (n × 4, row-major; their time is replaced) placed at time t.
  struct PastSites {
    int32_t t;
    const std::vector<int32_t>* coords;
  };
  /// The set of 4D set `current_id`'s sites (their time must exceed every past t) followed by
  /// each past step's sites at its time t, with current_id's stride. Its time slice at the
  /// current time (time_slice) holds the current sites in their order: a causal conv from the
  /// stacked set onto that slice reads exactly the current and the given past sites, the same
  /// pairs as on the whole window's set (time is a coordinate like any other). Throws like add().
  int add_stacked(int current_id, const std::vector<PastSites>& past);

  /// The sites of 4D set `id` with time >= t_min, in its row order (exact pruning: the layers
  /// whose outputs only recent scans need, motion_net.hpp). Canonical: a slice of a slice is a
  /// slice of their root, one that keeps every site is the set itself, and each (root, t_min) is
  /// made once, so equal site sets share an id and their kernel maps. No t_min: `id` itself.
  int time_slice(int id, std::optional<int32_t> t_min);
  /// The rows of set `set_id` that hold the sites of `sub_id`, a time slice of it (every row when
  /// they are the same set). Throws std::invalid_argument when sub_id is no slice of set_id.
  std::vector<int32_t> rows_within(int sub_id, int set_id) const;
  /// True when set sub_id is set_id or a time slice of it.
  bool slice_of(int sub_id, int set_id) const;

  size_t num_maps() const { return maps_.size(); }
  /// Drops every set and map.
  void clear();

 private:
  using MapKey = std::tuple<int, int, int, Kernel, Vec4i>;  // direction, in, out, kernel, dilation
  using StridedKey = std::tuple<int, Kernel, Vec4i>;

  ThreadPool* pool_ = nullptr;
  MapBuildOptions options_;
  std::vector<std::unique_ptr<CoordinateSet>> sets_;
  std::map<MapKey, std::unique_ptr<KernelMap>> maps_;
  std::map<StridedKey, int> strided_;
  std::map<std::pair<int, int32_t>, int> slices_;  // (root, t_min) -> slice
  int root_of(int id) const;
  /// A cached forward map between supersets of in_id and out_id (same roots, kernel, dilation),
  /// the smallest, from which their map can be cut (cut_map); null when there is none.
  const KernelMap* superset_map(int in_id, int out_id, const Kernel& kernel, const Vec4i& dilation) const;
};

// ---------------------------------------------------------------- the sparse tensor
/// Features on the sites of a coordinate set owned by a CoordinateManager.
struct SparseTensor {
  CoordinateManager* manager = nullptr;
  int set_id = -1;
  FeatureMatrix feats;

  SparseTensor() = default;
  SparseTensor(CoordinateManager* m, int id, FeatureMatrix f) : manager(m), set_id(id), feats(std::move(f)) {}

  /// Adds the sites to `m` and wraps the features (rows must match the sites).
  static SparseTensor from_coords(CoordinateManager& m, int dim, std::vector<int32_t> coords,
                                  FeatureMatrix feats, const Vec4i& stride,
                                  const std::optional<Vec4i>& shape = std::nullopt);

  const CoordinateSet& cset() const { return manager->set(set_id); }
  int dim() const { return cset().dim; }
  const Vec4i& stride() const { return cset().stride; }
  int64_t size() const { return feats.rows(); }
  int channels() const { return static_cast<int>(feats.cols()); }
  /// Same sites, new features.
  SparseTensor replace(FeatureMatrix f) const { return SparseTensor(manager, set_id, std::move(f)); }
};

/// The features of x on `set_id`, a time slice of x's set (a copy of x when it is x's set).
SparseTensor restrict_to(const SparseTensor& x, int set_id);

// ---------------------------------------------------------------- points <-> voxels
struct Voxelization {
  int dim = 0;
  std::vector<int32_t> sites;          // num_sites() × dim, in the order of their first point
  std::vector<int32_t> point_to_site;  // one per point
  int64_t num_sites() const { return dim ? static_cast<int64_t>(sites.size()) / dim : 0; }
};

/// Unique sites of integer point coordinates (n_points × dim), in order of first appearance, and
/// the site of every point. Throws std::out_of_range on coordinates that cannot be packed.
Voxelization voxelize(const int32_t* coords, int64_t n_points, int dim);
inline Voxelization voxelize(const std::vector<int32_t>& coords, int dim) {
  return voxelize(coords.data(), static_cast<int64_t>(coords.size()) / dim, dim);
}

/// Per-site mean of the features of its first `max_points` points in point order (sites without
/// points get 0). Points whose site is negative are ignored.
FeatureMatrix mean_of_first(const FeatureMatrix& point_feats, const std::vector<int32_t>& point_to_site,
                            int64_t n_sites, int max_points);

}  // namespace insmos
