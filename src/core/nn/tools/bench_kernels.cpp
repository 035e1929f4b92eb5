// bench_kernels: timings of the sparse / dense kernels at the sizes of DESIGN §10.
//
//   bench_kernels [--threads 1,2] [--reps N] [--quick] [--no-dense] [--no-sparse] [--channels 8,16,32]
//
// The 4D input is a synthetic LiDAR window (not uniform random): a 64-beam spinning sensor in a
// street (ground plane, building facades, parked cars, poles), 10 scans, the ego moving 1 m a
// scan, every scan already aligned into the current frame; voxels of 0.1 m, t = −j. The 3D input
// is the current scan in the detection range. Every timing is the minimum of --reps runs; the
// machine is shared and noisy, so compare ratios within one run. Results: docs/KERNELS.md.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <vector>

#include "insmos/nn/dense_conv.hpp"
#include "insmos/nn/kernel_isa.hpp"
#include "insmos/nn/sparse_conv.hpp"
#include "insmos/nn/sparse_tensor.hpp"
#include "insmos/nn/thread_pool.hpp"

using namespace insmos;

namespace {

int g_reps = 3;

double now_ms() {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

/// Minimum wall time of `reps` runs, in ms.
double time_ms(const std::function<void()>& f, int reps = -1) {
  if (reps < 0) reps = g_reps;
  double best = 1e300;
  for (int r = 0; r < reps; ++r) {
    const double t0 = now_ms();
    f();
    best = std::min(best, now_ms() - t0);
  }
  return best;
}

// ---------------------------------------------------------------- a synthetic LiDAR window
struct Box {
  float lo[3], hi[3];
};

/// Ray/box slab test: distance along the unit direction d from o, or -1.
float hit_box(const float o[3], const float d[3], const Box& b) {
  float t0 = 0.0f, t1 = 1e30f;
  for (int a = 0; a < 3; ++a) {
    if (std::abs(d[a]) < 1e-9f) {
      if (o[a] < b.lo[a] || o[a] > b.hi[a]) return -1.0f;
      continue;
    }
    float ta = (b.lo[a] - o[a]) / d[a], tb = (b.hi[a] - o[a]) / d[a];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta);
    t1 = std::min(t1, tb);
    if (t0 > t1) return -1.0f;
  }
  return t0 > 0.0f ? t0 : -1.0f;
}

std::vector<Box> street_scene(uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.0f, 1.0f);
  std::vector<Box> boxes;
  // facades on both sides, with gaps between buildings
  for (float x = -90.0f; x < 90.0f;) {
    const float len = 10.0f + 25.0f * u(rng), gap = 2.0f + 8.0f * u(rng);
    const float h = 6.0f + 15.0f * u(rng);
    boxes.push_back(Box{{x, 11.0f, 0.0f}, {x + len, 20.0f, h}});
    x += len + gap;
  }
  for (float x = -90.0f; x < 90.0f;) {
    const float len = 10.0f + 25.0f * u(rng), gap = 2.0f + 8.0f * u(rng);
    const float h = 6.0f + 15.0f * u(rng);
    boxes.push_back(Box{{x, -22.0f, 0.0f}, {x + len, -13.0f, h}});
    x += len + gap;
  }
  // parked cars on both kerbs, a few cars on the road
  for (float x = -80.0f; x < 80.0f; x += 5.5f + 6.0f * u(rng)) {
    if (u(rng) < 0.7f) boxes.push_back(Box{{x, 6.0f, 0.0f}, {x + 4.3f, 7.8f, 1.5f}});
    if (u(rng) < 0.7f) boxes.push_back(Box{{x, -9.0f, 0.0f}, {x + 4.3f, -7.2f, 1.5f}});
  }
  for (int i = 0; i < 6; ++i) {
    const float x = -60.0f + 120.0f * u(rng), y = u(rng) < 0.5f ? 1.5f : -4.0f;
    boxes.push_back(Box{{x, y, 0.0f}, {x + 4.5f, y + 1.9f, 1.6f}});
  }
  // poles and tree trunks
  for (float x = -85.0f; x < 85.0f; x += 12.0f)
    for (float y : {9.5f, -11.5f}) boxes.push_back(Box{{x, y, 0.0f}, {x + 0.3f, y + 0.3f, 6.0f}});
  return boxes;
}

/// Points (x, y, z) of one 64-beam scan from a sensor at (sx, 0, 1.73), in the current frame.
std::vector<float> scan(float sx, const std::vector<Box>& boxes, int azimuth_steps, uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> noise(0.0f, 0.02f);
  std::vector<float> pts;
  const float o[3] = {sx, 0.0f, 1.73f};
  const float kPi = 3.14159265f;
  for (int beam = 0; beam < 64; ++beam) {
    const float el = (2.0f - 26.8f * beam / 63.0f) * kPi / 180.0f;
    for (int a = 0; a < azimuth_steps; ++a) {
      const float az = (2.0f * kPi * a) / azimuth_steps;
      const float d[3] = {std::cos(el) * std::cos(az), std::cos(el) * std::sin(az), std::sin(el)};
      float best = 80.0f;
      if (d[2] < 0.0f) best = std::min(best, -o[2] / d[2]);  // ground z = 0
      for (const Box& b : boxes) {
        const float t = hit_box(o, d, b);
        if (t > 0.0f && t < best) best = t;
      }
      if (best >= 80.0f) continue;
      const float r = best + noise(rng);
      for (int c = 0; c < 3; ++c) pts.push_back(o[c] + r * d[c]);
    }
  }
  return pts;
}

struct Window {
  std::vector<int32_t> points4;  // n × 4 integer point coordinates (x, y, z, t) in 0.1 m / scans
  std::vector<int32_t> points3;  // current-scan points in the detection range, grid cells
  int64_t n_points = 0, n_current = 0;
};

Window make_window(int n_scans, int azimuth_steps) {
  const auto boxes = street_scene(1);
  Window w;
  for (int j = 0; j < n_scans; ++j) {
    const auto pts = scan(-1.0f * j, boxes, azimuth_steps, 100 + j);
    const int64_t n = static_cast<int64_t>(pts.size()) / 3;
    for (int64_t p = 0; p < n; ++p) {
      const float x = pts[3 * p], y = pts[3 * p + 1], z = pts[3 * p + 2];
      w.points4.insert(w.points4.end(), {int32_t(std::floor(x / 0.1f)), int32_t(std::floor(y / 0.1f)),
                                         int32_t(std::floor(z / 0.1f)), -j});
      if (j == 0 && x >= -60.0f && x < 60.0f && y >= -50.0f && y < 50.0f && z >= -3.0f && z < 1.0f) {
        w.points3.insert(w.points3.end(), {int32_t(std::floor((x + 60.0f) / 0.1f)),
                                           int32_t(std::floor((y + 50.0f) / 0.1f)),
                                           int32_t(std::floor((z + 3.0f) / 0.1f))});
      }
    }
    if (j == 0) w.n_current = n;
  }
  w.n_points = static_cast<int64_t>(w.points4.size()) / 4;
  return w;
}

// ---------------------------------------------------------------- helpers
ConvWeight rand_weight(int volume, int ci, int co, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-0.1f, 0.1f);
  std::vector<float> w(static_cast<size_t>(volume) * ci * co), b(co);
  for (float& x : w) x = u(rng);
  for (float& x : b) x = u(rng);
  return ConvWeight(volume, ci, co, std::move(w), std::move(b));
}

FeatureMatrix rand_feats(int64_t n, int c, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  FeatureMatrix f(n, c);
  for (int64_t i = 0; i < f.size(); ++i) f.data()[i] = u(rng);
  return f;
}

DenseTensor rand_dense(int c, int h, int w, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  DenseTensor t(c, h, w);
  for (float& x : t.data) x = u(rng);
  return t;
}

std::vector<float> rand_vec(size_t n, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-0.05f, 0.05f);
  std::vector<float> v(n);
  for (float& x : v) x = u(rng);
  return v;
}

std::vector<int> parse_list(const char* s) {
  std::vector<int> v;
  for (const char* p = s; *p;) {
    v.push_back(std::atoi(p));
    while (*p && *p != ',') ++p;
    if (*p == ',') ++p;
  }
  return v;
}

/// Best time of `reps` runs of step(m) on a fresh manager prepared by setup(m) (not timed).
double time_step(ThreadPool* pool, const MapBuildOptions& o, const std::function<void(CoordinateManager&)>& setup,
                 const std::function<void(CoordinateManager&)>& step) {
  double best = 1e300;
  for (int r = 0; r < g_reps; ++r) {
    CoordinateManager m(pool);
    m.set_options(o);
    setup(m);
    const double t0 = now_ms();
    step(m);
    best = std::min(best, now_ms() - t0);
  }
  return best;
}

const char* algo_name(ConvAlgorithm a) {
  switch (a) {
    case ConvAlgorithm::kTiles: return "tiles";
    case ConvAlgorithm::kTilesEigen: return "tiles+eigen";
    case ConvAlgorithm::kTapGemm: return "tap-gemm";
    default: return "auto";
  }
}

struct Options {
  int tile_rows = MapBuildOptions().tile_rows;
  std::vector<int> threads{1, 2};
  std::vector<int> channels{8, 16, 32};
  bool quick = false, dense = true, sparse = true, alternatives = true;
};

// ---------------------------------------------------------------- the sparse part
void bench_sparse(const Options& opt) {
  const int n_scans = 10;
  const int azimuth = 2000;
  double t0 = now_ms();
  const Window w = make_window(n_scans, azimuth);
  std::printf("\n## synthetic LiDAR window: %d scans, %lld points (%lld in the current scan), generated in %.0f ms\n",
              n_scans, (long long)w.n_points, (long long)w.n_current, now_ms() - t0);

  Voxelization vox4, vox3;
  const double t_vox4 = time_ms([&] { vox4 = voxelize(w.points4, 4); });
  const double t_vox3 = time_ms([&] { vox3 = voxelize(w.points3, 3); });
  std::printf("voxelize 4D: %lld points -> %lld sites in %.1f ms; 3D: %lld points -> %lld sites in %.1f ms (1 thread)\n",
              (long long)w.n_points, (long long)vox4.num_sites(), t_vox4, (long long)(w.points3.size() / 3),
              (long long)vox3.num_sites(), t_vox3);

  const Kernel k3_4 = Kernel::cube(4, 3), k5 = Kernel::make(4, {5, 5, 5, 1}), k2 = Kernel::make(4, {2, 2, 2, 1});
  const Kernel k3_3 = Kernel::cube(3, 3), kz = Kernel::make(3, {1, 1, 3}, {0, 0, 0});
  const Vec4i s1{1, 1, 1, 1};

  for (int threads : opt.threads) {
    ThreadPool pool(threads);
    std::printf("\n### maps, %d thread%s\n", threads, threads > 1 ? "s" : "");
    std::printf("%-44s %10s %10s %8s %9s\n", "step", "sites", "pairs", "ms", "pairs/site");
    auto row = [](const std::string& name, int64_t sites, int64_t pairs, double ms) {
      std::printf("%-44s %10lld %10lld %8.1f %9.2f\n", name.c_str(), (long long)sites, (long long)pairs, ms,
                  sites ? double(pairs) / sites : 0.0);
    };
    // set construction (validation + radix sort) and the hash (built on first use)
    {
      const double ms = time_ms([&] {
        CoordinateManager m0(&pool);
        m0.add(4, vox4.sites, s1);
      });
      row("4D set add (validate, radix sort), stride 1", vox4.num_sites(), 0, ms);
      CoordinateManager m0(&pool);
      const int id0 = m0.add(4, vox4.sites, s1);
      const double hms = time_ms([&] { m0.set(id0).hash(); }, 1);
      row("4D hash build (first find()), stride 1", vox4.num_sites(), 0, hms);
    }
    // strided levels (site generation + forward map), then the maps of every level
    std::vector<int> levels;
    CoordinateManager m(&pool);
    MapBuildOptions mopt;
    mopt.tile_rows = opt.tile_rows;
    m.set_options(mopt);
    levels.push_back(m.add(4, vox4.sites, s1));
    for (int l = 1; l <= 3; ++l) {
      const CoordinateSet& prev = m.set(levels.back());
      const double ms = time_step(
          &pool, mopt, [&](CoordinateManager& t) { t.add(4, prev.coords, prev.stride); },
          [&](CoordinateManager& t) { t.strided_set(0, k2, {2, 2, 2, 1}); });
      const int id = m.strided_set(levels.back(), k2, {2, 2, 2, 1});
      row("4D strided k2 s2 -> stride " + std::to_string(1 << l) + " (sites+map)", m.set(id).size(),
          m.kernel_map(levels.back(), id, k2, prev.stride).num_pairs(), ms);
      levels.push_back(id);
    }
    struct Variant {
      const char* name;
      MapBuildOptions::Method method;
      bool sym, prefetch;
    };
    const std::vector<Variant> variants{{"", MapBuildOptions::Method::kMerge, true, true},
                                        {" (merge, no symmetry)", MapBuildOptions::Method::kMerge, false, true},
                                        {" (hash, prefetch)", MapBuildOptions::Method::kHash, true, true},
                                        {" (hash, no prefetch)", MapBuildOptions::Method::kHash, true, false},
                                        {" (hash, no symmetry)", MapBuildOptions::Method::kHash, false, true}};
    for (int l = 0; l <= 3; ++l) {
      const int id = levels[l];
      for (const Variant& v : variants) {
        if (v.name[0] && (!opt.alternatives || l > 0)) continue;
        MapBuildOptions o = mopt;
        o.method = v.method;
        o.use_symmetry = v.sym;
        o.prefetch = v.prefetch;
        int64_t pairs = 0;
        // the set (and for the hash variants its hash) is built outside the timed part
        double best = 1e300;
        for (int r = 0; r < g_reps; ++r) {
          CoordinateManager tmp(&pool);
          tmp.set_options(o);
          const int t = tmp.add(4, m.set(id).coords, m.set(id).stride);
          if (v.method == MapBuildOptions::Method::kHash) tmp.set(t).hash();
          const double t0 = now_ms();
          pairs = tmp.submanifold_map(t, k3_4).num_pairs();
          best = std::min(best, now_ms() - t0);
        }
        row("4D subm k3 map, stride " + std::to_string(1 << l) + v.name, m.set(id).size(), pairs, best);
      }
    }
    {
      int64_t pairs = 0;
      const double ms = time_step(
          &pool, mopt, [&](CoordinateManager& t) { t.add(4, vox4.sites, s1); },
          [&](CoordinateManager& t) { pairs = t.submanifold_map(0, k5).num_pairs(); });
      row("4D subm k(5,5,5,1) map, stride 1", vox4.num_sites(), pairs, ms);
    }
    for (int l = 0; l < 3; ++l) {
      int64_t pairs = 0;
      const CoordinateSet& fine = m.set(levels[l]);
      const double ms = time_step(
          &pool, mopt,
          [&](CoordinateManager& t) {
            t.add(4, fine.coords, fine.stride);
            t.strided_set(0, k2, {2, 2, 2, 1});
          },
          [&](CoordinateManager& t) { pairs = t.transposed_map(1, 0, k2).num_pairs(); });
      row("4D transposed k2 map, stride " + std::to_string(2 << l) + " -> " + std::to_string(1 << l) +
              " (derived)",
          fine.size(), pairs, ms);
    }
    // 3D detector chain
    CoordinateManager m3(&pool);
    m3.set_options(mopt);
    std::vector<int> lv3;
    {
      const double ms = time_ms([&] {
        CoordinateManager tmp(&pool);
        tmp.add(3, vox3.sites, s1, Vec4i{1200, 1000, 40, 1});
      });
      lv3.push_back(m3.add(3, vox3.sites, s1, Vec4i{1200, 1000, 40, 1}));
      row("3D set add (stride 1, bounded)", vox3.num_sites(), 0, ms);
    }
    for (int l = 1; l <= 3; ++l) {
      const int prev = lv3.back();
      const CoordinateSet& ps = m3.set(prev);
      const double ms = time_step(
          &pool, mopt, [&](CoordinateManager& t) { t.add(3, ps.coords, ps.stride, ps.shape); },
          [&](CoordinateManager& t) { t.strided_set(0, k3_3, {2, 2, 2, 1}); });
      const int id = m3.strided_set(prev, k3_3, {2, 2, 2, 1});
      row("3D strided k3 s2 p1 -> stride " + std::to_string(1 << l) + " (sites+map)", m3.set(id).size(),
          m3.kernel_map(prev, id, k3_3, ps.stride).num_pairs(), ms);
      lv3.push_back(id);
    }
    {
      const int id = m3.strided_set(lv3.back(), kz, {1, 1, 2, 1});
      row("3D conv_out k(1,1,3) s(1,1,2) -> (8,8,16)", m3.set(id).size(),
          m3.kernel_map(lv3.back(), id, kz, m3.set(lv3.back()).stride).num_pairs(), 0.0);
    }
    for (int l = 0; l <= 3; ++l) {
      const CoordinateSet& cs = m3.set(lv3[l]);
      int64_t pairs = 0;
      const double ms = time_step(
          &pool, mopt, [&](CoordinateManager& t) { t.add(3, cs.coords, cs.stride, cs.shape); },
          [&](CoordinateManager& t) { pairs = t.submanifold_map(0, k3_3).num_pairs(); });
      row("3D subm k3 map, stride " + std::to_string(1 << l), cs.size(), pairs, ms);
    }

    // ------------------------------------------------ convolutions
    std::printf("\n### convolutions, %d thread%s (GFLOP/s = 2 · pairs · c_in · c_out / time)\n", threads,
                threads > 1 ? "s" : "");
    std::printf("%-40s %-9s %-12s %-8s %9s %9s\n", "map", "channels", "algorithm", "isa", "ms", "GFLOP/s");
    auto conv_row = [&](const std::string& name, const KernelMap& map, int ci, int co, ConvAlgorithm algo,
                        KernelIsa isa) {
      const FeatureMatrix x = rand_feats(map.n_in, ci, 5);
      const ConvWeight wt = rand_weight(map.volume, ci, co, 6);
      FeatureMatrix out;
      set_kernel_isa(isa);
      const double ms = time_ms([&] { apply_kernel_map(map, x, wt, Epilogue{true, nullptr}, out, &pool, algo); });
      reset_kernel_isa();
      const double gflop = 2.0 * map.num_pairs() * ci * co * 1e-9;
      std::printf("%-40s %3d->%-4d %-12s %-8s %9.2f %9.1f\n", name.c_str(), ci, co, algo_name(algo),
                  algo == ConvAlgorithm::kTiles ? kernel_isa_name(isa) : "-", ms, gflop / (ms * 1e-3));
    };
    const KernelIsa best = best_kernel_isa();
    struct Named {
      std::string name;
      const KernelMap* map;
    };
    std::vector<Named> maps4;
    for (int l = 0; l <= 3; ++l)
      maps4.push_back({"4D subm k3, stride " + std::to_string(1 << l), &m.submanifold_map(levels[l], k3_4)});
    for (const Named& nm : maps4)
      for (int c : opt.channels) {
        conv_row(nm.name, *nm.map, c, c, ConvAlgorithm::kTiles, best);
        if (opt.alternatives && nm.map == maps4.front().map) {
          for (KernelIsa isa : {KernelIsa::kAvx2, KernelIsa::kGeneric})
            if (static_cast<int>(isa) < static_cast<int>(best)) conv_row(nm.name, *nm.map, c, c, ConvAlgorithm::kTiles, isa);
          conv_row(nm.name, *nm.map, c, c, ConvAlgorithm::kTilesEigen, best);
          conv_row(nm.name, *nm.map, c, c, ConvAlgorithm::kTapGemm, best);
        }
      }
    conv_row("4D subm k(5,5,5,1), stride 1 (stem)", m.submanifold_map(levels[0], k5), 1, 8, ConvAlgorithm::kTiles, best);
    for (int l = 0; l < 3; ++l) {
      const int c = opt.channels[std::min<size_t>(l, opt.channels.size() - 1)];
      conv_row("4D strided k2, stride " + std::to_string(1 << l) + " -> " + std::to_string(2 << l),
               m.kernel_map(levels[l], levels[l + 1], k2, m.set(levels[l]).stride), c, c, ConvAlgorithm::kTiles, best);
      conv_row("4D transposed k2, stride " + std::to_string(2 << l) + " -> " + std::to_string(1 << l),
               m.transposed_map(levels[l + 1], levels[l], k2), c, c, ConvAlgorithm::kTiles, best);
    }
    for (int l = 0; l <= 3; ++l)
      for (int c : opt.channels)
        conv_row("3D subm k3, stride " + std::to_string(1 << l), m3.submanifold_map(lv3[l], k3_3), c, c,
                 ConvAlgorithm::kTiles, best);
    {
      const FeatureMatrix x = rand_feats(m.set(levels[0]).size(), 8, 7);
      const ConvWeight wl = rand_weight(1, 8, 16, 8);
      const double ms = time_ms([&] { linear(x, wl, Epilogue{}, &pool); });
      std::printf("%-40s %3d->%-4d %-12s %-8s %9.2f %9.1f\n", "4D linear (1x1), stride 1", 8, 16, "tiles",
                  kernel_isa_name(best), ms, 2.0 * x.rows() * 8 * 16 * 1e-9 / (ms * 1e-3));
    }
  }
}

// ---------------------------------------------------------------- the dense part
void bench_dense(const Options& opt) {
  std::printf("\n## dense BEV backbone layers (CHW)\n");
  for (int threads : opt.threads) {
    ThreadPool pool(threads);
    std::printf("\n### %d thread%s\n", threads, threads > 1 ? "s" : "");
    std::printf("%-40s %-8s %9s %9s\n", "layer", "isa", "ms", "GFLOP/s");
    auto run = [&](const std::string& name, const std::function<void()>& f, double gflop) {
      for (KernelIsa isa : {best_kernel_isa(), KernelIsa::kGeneric}) {
        set_kernel_isa(isa);
        const double ms = time_ms(f, std::max(1, g_reps - 1));
        reset_kernel_isa();
        std::printf("%-40s %-8s %9.2f %9.1f\n", name.c_str(), kernel_isa_name(isa), ms, gflop / (ms * 1e-3));
        if (best_kernel_isa() == KernelIsa::kGeneric) break;
      }
    };
    const int H = 125, W = 150;
    for (auto [ci, co] : std::vector<std::pair<int, int>>{{256, 128}, {128, 128}, {64, 64}}) {
      const DenseTensor x = rand_dense(ci, H, W, 3);
      const Conv2dWeight wc(co, ci, 3, 3, rand_vec(size_t(co) * ci * 9, 4), rand_vec(co, 5));
      DenseTensor y;
      run("conv3x3 pad1 " + std::to_string(ci) + "->" + std::to_string(co) + " 125x150",
          [&] { conv2d(x, wc, 1, true, y, &pool); }, 2.0 * H * W * ci * co * 9 * 1e-9);
    }
    {
      const DenseTensor x = rand_dense(128, H, W, 5);
      const ConvTranspose2dWeight wt(128, 256, 2, 2, rand_vec(size_t(128) * 256 * 4, 6), rand_vec(256, 7));
      DenseTensor y;
      run("deconv2x2 s2 128->256 125x150", [&] { conv_transpose2d(x, wt, true, y, &pool); },
          2.0 * H * W * 128 * 256 * 4 * 1e-9);
      const DenseTensor x2 = rand_dense(256, 250, 300, 7);
      const Conv2dWeight w1(8, 256, 1, 1, rand_vec(size_t(8) * 256, 8), rand_vec(8, 9));
      run("conv1x1 256->8 250x300 (head)", [&] { conv2d(x2, w1, 0, false, y, &pool); },
          2.0 * 250 * 300 * 256 * 8 * 1e-9);
    }
  }
  (void)opt;
}

}  // namespace

int main(int argc, char** argv) {
  Options opt;
  std::string cmd;
  for (int i = 0; i < argc; ++i) cmd += std::string(i ? " " : "") + argv[i];
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--threads" && i + 1 < argc)
      opt.threads = parse_list(argv[++i]);
    else if (a == "--channels" && i + 1 < argc)
      opt.channels = parse_list(argv[++i]);
    else if (a == "--tile-rows" && i + 1 < argc)
      opt.tile_rows = std::atoi(argv[++i]);
    else if (a == "--reps" && i + 1 < argc)
      g_reps = std::max(1, std::atoi(argv[++i]));
    else if (a == "--quick") {
      opt.quick = true;
      opt.alternatives = false;
      g_reps = 1;
    } else if (a == "--no-dense")
      opt.dense = false;
    else if (a == "--no-sparse")
      opt.sparse = false;
    else if (a == "--no-alternatives")
      opt.alternatives = false;
    else {
      std::fprintf(stderr,
                   "usage: %s [--threads 1,2] [--channels 8,16,32] [--reps N] [--tile-rows N] [--quick] [--no-dense] "
                   "[--no-sparse] [--no-alternatives]\n",
                   argv[0]);
      return 2;
    }
  }
  std::printf("# bench_kernels\ncommand: %s\nkernel ISA: %s (best of this CPU); compiler: %s; build:%s%s\n",
              cmd.c_str(), kernel_isa_name(best_kernel_isa()), __VERSION__,
#ifdef __AVX2__
              " -mavx2",
#else
              " generic x86-64 (no -march)",
#endif
#ifdef __AVX512F__
              " -mavx512f"
#else
              ""
#endif
  );
  {
    char load[128] = "?";
    if (FILE* f = std::fopen("/proc/loadavg", "r")) {
      if (!std::fgets(load, sizeof load, f)) std::snprintf(load, sizeof load, "?");
      std::fclose(f);
    }
    std::printf("load average at start: %s", load);
  }
  if (opt.sparse) bench_sparse(opt);
  if (opt.dense) bench_dense(opt);
  if (FILE* f = std::fopen("/proc/loadavg", "r")) {
    char load[128];
    if (std::fgets(load, sizeof load, f)) std::printf("\nload average at the end: %s", load);
    std::fclose(f);
  }
  return 0;
}
