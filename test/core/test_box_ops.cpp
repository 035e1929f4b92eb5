// Box geometry (include/insmos/box_ops.hpp) against values of training/insmos_train/box_ops.py
// and hand-computed cases.
#include <gtest/gtest.h>

#include <cmath>
#include <random>

#include "insmos/box_ops.hpp"
#include "insmos/detector.hpp"

namespace insmos {
namespace {

TEST(BoxOps, BevIouMatchesThePythonReference) {
  // values printed by box_ops.bev_iou
  EXPECT_DOUBLE_EQ(bev_iou({0, 0, 0, 2, 2, 1, 0}, {1, 0, 0, 2, 2, 1, 0}), 0.3333333333333333);
  EXPECT_NEAR(bev_iou({0, 0, 0, 1, 1, 1, 0}, {0, 0, 0, 1, 1, 1, M_PI / 4}), 0.7071067811865475, 1e-15);
  EXPECT_NEAR(bev_iou({1.5, -2.0, 0, 4.2, 1.9, 1.6, 0.3}, {2.4, -1.1, 0.2, 3.9, 1.7, 1.5, -0.7}), 0.26023107562926495,
              1e-15);
  EXPECT_DOUBLE_EQ(bev_iou({0, 0, 0, 4, 2, 1, 0.4}, {0, 0, 5, 4, 2, 1, 0.4}), 1.0);  // BEV only: z ignored
  EXPECT_EQ(bev_iou({0, 0, 0, 2, 2, 1, 0}, {10, 0, 0, 2, 2, 1, 0}), 0.0);            // circles apart
  EXPECT_EQ(bev_iou({0, 0, 0, 2, 2, 1, 0}, {2.05, 0, 0, 2, 2, 1, 0.0}), 0.0);        // circles overlap, boxes not
}

TEST(BoxOps, CornersAreCounterClockwise) {
  const auto c = bev_corners({1, 2, 0, 4, 2, 1, M_PI / 2});
  EXPECT_NEAR(c[0][0], 0, 1e-12);  // (l/2, w/2) rotated by 90 degrees: (-w/2, l/2)
  EXPECT_NEAR(c[0][1], 4, 1e-12);
  double area = 0;
  for (int i = 0; i < 4; ++i) area += c[i][0] * c[(i + 1) % 4][1] - c[(i + 1) % 4][0] * c[i][1];
  EXPECT_NEAR(0.5 * area, 8.0, 1e-12);
}

TEST(BoxOps, NmsVisitsByScoreWithStableTies) {
  const std::vector<BoxParams> boxes{{0, 0, 0, 4, 2, 1.5, 0},  {0.5, 0.2, 0, 4, 2, 1.5, 0.1}, {10, 0, 0, 4, 2, 1.5, 0},
                                     {10.2, 0, 0, 4, 2, 1.5, 1.0}, {20, 0, 0, 1, 1, 1, 0}};
  const std::vector<double> scores{0.5, 0.9, 0.3, 0.3, 0.7};
  // box_ops.nms_bev: [1 4 2] and, keeping 2, [1 4]
  EXPECT_EQ(nms_bev(boxes, scores, 0.01, 10), (std::vector<int64_t>{1, 4, 2}));
  EXPECT_EQ(nms_bev(boxes, scores, 0.01, 2), (std::vector<int64_t>{1, 4}));
  EXPECT_EQ(nms_bev(boxes, scores, 0.99, 10), (std::vector<int64_t>{1, 4, 0, 2, 3}));
  EXPECT_TRUE(nms_bev({}, {}, 0.1, 10).empty());
}

TEST(BoxOps, VoxelsInBoxesUseTheLevelsScale) {
  // a car box centred at (1.2, 1.1, 0.5) m, 0.9 x 0.5 x 0.3 m; stride 2 at 0.1 m: scale 0.2 m,
  // centre (6, 5.5, 2.5) cells, half sizes (2.25, 1.25, 0.75) cells
  Detections det;
  det.boxes = {{1.2, 1.1, 0.5, 0.9, 0.5, 0.3, 0.0}, {0.0, 0.0, 0.0, 0.1, 0.1, 0.1, 0.0}};
  det.labels = {1, 2};
  det.scores = {0.9, 0.8};
  const std::vector<int32_t> cells{6, 5, 2, 4, 5, 2, 3, 5, 2, 6, 7, 2, 6, 5, 4, 0, 0, 0};
  const FeatureMatrix oh = voxels_in_boxes(cells.data(), 6, det, 3, {0, 0, 0}, 0.1, 2);
  const float expected[6][3] = {{0, 1, 0}, {0, 1, 0}, {0, 0, 0}, {0, 0, 0}, {0, 0, 0}, {0, 0, 1}};
  for (int i = 0; i < 6; ++i)
    for (int k = 0; k < 3; ++k) EXPECT_EQ(oh(i, k), expected[i][k]) << i << " " << k;
  // rotated by 90 degrees the long side runs along y: (6, 7) is inside, (4, 5) is not
  det.boxes[0][6] = M_PI / 2;
  const FeatureMatrix r = voxels_in_boxes(cells.data(), 6, det, 3, {0, 0, 0}, 0.1, 2);
  EXPECT_EQ(r(1, 1), 0.0f);
  EXPECT_EQ(r(3, 1), 1.0f);
}

TEST(BoxOps, VoxelsInBoxesGiveTheAllPairsAnswer) {
  // voxels_in_boxes only tests the boxes listed in a voxel's coarse BEV cell: the answer must be
  // that of testing every voxel against every box (the definition, written out here), with
  // rotated, tiny, huge, far-away and non-finite boxes, at strides 1 and 4.
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u01(0.0, 1.0);
  const std::array<double, 3> origin{-60.0, -50.0, -3.0};
  for (int stride : {1, 4}) {
    const int64_t n = 20000;
    std::vector<int32_t> cells(static_cast<size_t>(3 * n));
    for (int64_t i = 0; i < n; ++i) {
      cells[3 * i] = static_cast<int32_t>(u01(rng) * 1200 / stride);
      cells[3 * i + 1] = static_cast<int32_t>(u01(rng) * 1000 / stride);
      cells[3 * i + 2] = static_cast<int32_t>(u01(rng) * 40 / stride);
    }
    if (stride == 4) {  // two voxels far apart: the coarse grid must grow its cells, not its size
      cells[0] = 32000;
      cells[4] = -32000;
    }
    Detections det;
    for (int k = 0; k < 150; ++k) {
      const double l = k % 10 == 0 ? 30.0 : 0.3 + 5 * u01(rng);
      det.boxes.push_back({-70 + 140 * u01(rng), -60 + 120 * u01(rng), -3 + 4 * u01(rng), l, 0.2 + 2 * u01(rng),
                           0.5 + 2 * u01(rng), (u01(rng) - 0.5) * 7});
      det.labels.push_back(k % 4 == 3 ? 7 : k % 3);  // label 7: no such class, ignored
      det.scores.push_back(0.5);
    }
    det.boxes.push_back({0, 0, 0, std::nan(""), 1, 1, 0});
    det.boxes.push_back({5, 5, 0, HUGE_VAL, 1, 1e9, 0.3});
    det.boxes.push_back({std::nan(""), 0, 0, 2, 2, 2, 0});
    for (int k = 0; k < 3; ++k) {
      det.labels.push_back(k);
      det.scores.push_back(0.5);
    }
    const FeatureMatrix got = voxels_in_boxes(cells.data(), n, det, 3, origin, 0.1, stride);
    FeatureMatrix want = FeatureMatrix::Zero(n, 3);
    const double scale = 0.1 * stride;
    for (size_t k = 0; k < det.boxes.size(); ++k) {
      const BoxParams& b = det.boxes[k];
      if (det.labels[k] >= 3) continue;
      const double c = std::cos(b[6]), s = std::sin(b[6]);
      for (int64_t i = 0; i < n; ++i) {
        double d[3], half[3];
        for (int a = 0; a < 3; ++a) {
          d[a] = cells[3 * i + a] - (b[static_cast<size_t>(a)] - origin[static_cast<size_t>(a)]) / scale;
          half[a] = b[static_cast<size_t>(3 + a)] / scale / 2;
        }
        const double along = c * d[0] + s * d[1], across = -s * d[0] + c * d[1];
        if (std::abs(along) <= half[0] && std::abs(across) <= half[1] && std::abs(d[2]) <= half[2])
          want(i, det.labels[k]) = 1.0f;
      }
    }
    EXPECT_GT(want.sum(), 100.0f) << "the case must put voxels in boxes";
    EXPECT_LT(want.sum(), static_cast<float>(n)) << "and leave some out";
    EXPECT_TRUE(got == want) << "stride " << stride << ": " << (got - want).cwiseAbs().sum() << " entries differ";
  }
}

TEST(BoxOps, PointsInBoxesFirstBoxWinsAndTheLiftDropsTheGround) {
  PointsXYZI p(4, 4);
  p << 0.0f, 0.0f, -0.74f, 0,  // just above the bottom of box 0 before the lift, below it after
      0.5f, 0.0f, 0.0f, 0,     // in boxes 0 and 1: box 0
      1.9f, 0.0f, 0.0f, 0,     // only in box 1
      9.0f, 9.0f, 0.0f, 0;     // in none
  const std::vector<BoxParams> boxes{{0, 0, 0, 2, 2, 1.5, 0}, {1.5, 0, 0, 2, 2, 1.5, 0}};
  EXPECT_EQ(points_in_boxes(p, boxes, 0.0), (std::vector<int32_t>{0, 0, 1, -1}));
  EXPECT_EQ(points_in_boxes(p, boxes, 0.03), (std::vector<int32_t>{-1, 0, 1, -1}));
  Box b;
  b.center = {1.5, 0, 0};
  b.size = {2, 2, 1.5};
  EXPECT_EQ(points_in_boxes(p, std::vector<Box>{b}), (std::vector<int32_t>{-1, 1 - 1, 0, -1}));
}

TEST(BoxOps, DecodeKeepsPeaksSortsStablyAndSuppresses) {
  DetectorConfig cfg;  // 0.4 m cells from x = -60, y = -50
  cfg.peak_kernel = 3;
  cfg.score_threshold = 0.1;
  cfg.classes = {"Car", "Pedestrian", "Cyclist"};
  DenseTensor head(3 + 8, 6, 8);
  for (int c = 0; c < 3; ++c)
    for (int64_t q = 0; q < head.plane(); ++q) head.channel(c)[q] = -10;
  // codes: dx = dy = 0.5, z = -1, sizes 1 x 1 x 1 (log 0), yaw 0 (sin 0, cos 1)
  for (int64_t q = 0; q < head.plane(); ++q) {
    head.channel(3 + 0)[q] = 0.5f;
    head.channel(3 + 1)[q] = 0.5f;
    head.channel(3 + 2)[q] = -1.0f;
    head.channel(3 + 7)[q] = 1.0f;
  }
  head.at(1, 1, 1) = 2.0f;  // a pedestrian peak
  head.at(0, 1, 2) = 1.0f;  // its neighbour: not a peak
  head.at(2, 4, 6) = 2.0f;  // a cyclist peak with the same score: later cell index, second
  head.at(0, 4, 2) = -1.0f; // a car peak below the threshold? sigmoid(-1) = 0.27 >= 0.1: kept, third
  const Detections d = decode_heads(head, 3, cfg);
  ASSERT_EQ(d.size(), 3u);
  EXPECT_EQ(d.labels, (std::vector<int>{1, 2, 0}));
  EXPECT_DOUBLE_EQ(d.boxes[0][0], (1 + 0.5) * 0.4 - 60);
  EXPECT_DOUBLE_EQ(d.boxes[0][1], (1 + 0.5) * 0.4 - 50);
  EXPECT_DOUBLE_EQ(d.boxes[1][0], (6 + 0.5) * 0.4 - 60);
  EXPECT_DOUBLE_EQ(d.boxes[0][3], 1.0);
  EXPECT_DOUBLE_EQ(d.boxes[0][6], 0.0);
  EXPECT_DOUBLE_EQ(d.scores[0], static_cast<double>(1.0f / (1.0f + std::exp(-2.0f))));
  // without peak extraction the neighbour is a candidate too, and NMS removes it (0.4 m apart)
  cfg.peak_kernel = 0;
  cfg.nms_iou = 0.01;
  const Detections e = decode_heads(head, 3, cfg);
  EXPECT_EQ(e.labels, (std::vector<int>{1, 2, 0}));
  EXPECT_DOUBLE_EQ(e.boxes[2][0], (2 + 0.5) * 0.4 - 60);  // the car at row 4, column 2
  cfg.pre_max = 2;  // only the two best candidates are decoded
  EXPECT_EQ(decode_heads(head, 3, cfg).labels, (std::vector<int>{1, 2}));
}

}  // namespace
}  // namespace insmos
