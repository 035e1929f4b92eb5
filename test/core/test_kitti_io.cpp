#include "insmos/kitti_io.hpp"

#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <random>
#include <sstream>
#include <string>

#include <gtest/gtest.h>
#include <unistd.h>

namespace insmos {
namespace {

namespace fs = std::filesystem;

// ---------------------------------------------------------------- helpers
class TempDir {
 public:
  TempDir() {
    static std::atomic<int> counter{0};
    path_ = fs::temp_directory_path() /
            ("insmos_test_kitti_io_" + std::to_string(::getpid()) + "_" + std::to_string(counter++));
    fs::remove_all(path_);
    fs::create_directories(path_);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path_, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  const fs::path& path() const { return path_; }
  fs::path operator/(const std::string& name) const { return path_ / name; }

 private:
  fs::path path_;
};

void write_text(const fs::path& path, const std::string& text) {
  fs::create_directories(path.parent_path());
  std::ofstream(path) << text;
}

std::string read_text(const fs::path& path) {
  std::ifstream in(path);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

void write_raw(const fs::path& path, std::size_t bytes) {
  fs::create_directories(path.parent_path());
  std::ofstream(path, std::ios::binary) << std::string(bytes, '\x01');
}

// Runs `f`, expects an exception of type E whose message contains every one of `parts`.
template <typename E, typename F>
void expect_error(F&& f, std::initializer_list<std::string> parts) {
  try {
    f();
    ADD_FAILURE() << "no exception";
  } catch (const E& e) {
    const std::string what = e.what();
    for (const std::string& part : parts) {
      EXPECT_NE(what.find(part), std::string::npos) << "'" << part << "' not in: " << what;
    }
    const std::runtime_error* base = &e;  // every error is a std::runtime_error
    EXPECT_NE(base, nullptr);
  }
}

PointsXYZI random_points(int n, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-80.0f, 80.0f);
  PointsXYZI p(n, 4);
  for (int i = 0; i < n; ++i) p.row(i) << u(rng), u(rng), u(rng) / 10.0f, std::abs(u(rng)) / 80.0f;
  return p;
}

Eigen::Matrix4d random_rigid(std::mt19937& rng) {
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  const Eigen::Quaterniond q = Eigen::Quaterniond(u(rng), u(rng), u(rng), u(rng)).normalized();
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  m.topLeftCorner<3, 3>() = q.toRotationMatrix();
  m.topRightCorner<3, 1>() = 20.0 * Eigen::Vector3d(u(rng), u(rng), u(rng));
  return m;
}

// KITTI sequence 00's Tr (LiDAR -> camera 0).
Eigen::Matrix4d kitti_tr() {
  Eigen::Matrix4d tr = Eigen::Matrix4d::Identity();
  tr.topRows<3>() << 4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03,
      -1.198459927713e-02, -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01,
      -5.403984729748e-02, 9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03,
      -2.921968648686e-01;
  return tr;
}

std::string row12(const Eigen::Matrix4d& m) {
  std::string line;
  char buffer[40];
  for (int r = 0; r < 3; ++r) {
    for (int c = 0; c < 4; ++c) {
      std::snprintf(buffer, sizeof buffer, "%.17g ", m(r, c));
      line += buffer;
    }
  }
  return line;
}

// ---------------------------------------------------------------- scans
TEST(KittiScan, RoundTripIsByteExact) {
  TempDir tmp;
  const PointsXYZI points = random_points(1000, 1);
  const fs::path path = tmp / "velodyne/000000.bin";
  write_scan(path, points);
  EXPECT_EQ(fs::file_size(path), 1000u * 16u);
  const PointsXYZI back = read_scan(path);
  ASSERT_EQ(back.rows(), 1000);
  EXPECT_TRUE((back.array() == points.array()).all());

  // The file is x, y, z, intensity float32 interleaved, point after point.
  std::ifstream in(path, std::ios::binary);
  float raw[8];
  in.read(reinterpret_cast<char*>(raw), sizeof raw);
  for (int k = 0; k < 8; ++k) EXPECT_EQ(raw[k], points(k / 4, k % 4));
}

TEST(KittiScan, EmptyScanIsZeroPoints) {
  TempDir tmp;
  write_scan(tmp / "empty.bin", PointsXYZI(0, 4));
  EXPECT_EQ(read_scan(tmp / "empty.bin").rows(), 0);
}

TEST(KittiScan, TruncatedFileIsFormatError) {
  TempDir tmp;
  const fs::path path = tmp / "cut.bin";
  write_raw(path, 16 * 10 + 7);
  expect_error<FormatError>([&] { read_scan(path); }, {path.string(), "167", "multiple of 16"});
}

TEST(KittiScan, MissingFileIsFileError) {
  TempDir tmp;
  const fs::path path = tmp / "nope.bin";
  expect_error<FileError>([&] { read_scan(path); }, {path.string(), "no such file"});
  expect_error<KittiIoError>([&] { read_scan(tmp.path()); }, {tmp.path().string(), "folder"});
}

// ---------------------------------------------------------------- labels
TEST(KittiLabels, RoundTripAndBitLayout) {
  TempDir tmp;
  std::vector<std::uint16_t> semantic = {0, 1, 9, 40, 252, 255, 65535};
  std::vector<std::uint16_t> instance = {0, 0, 3, 0, 17, 65535, 1};
  const fs::path path = tmp / "labels/000000.label";
  write_labels(path, semantic, instance);
  const Labels back = read_labels(path, semantic.size());
  EXPECT_EQ(back.semantic, semantic);
  EXPECT_EQ(back.instance, instance);
  EXPECT_EQ(back.size(), semantic.size());

  std::ifstream in(path, std::ios::binary);
  std::vector<std::uint32_t> raw(semantic.size());
  in.read(reinterpret_cast<char*>(raw.data()), static_cast<std::streamsize>(raw.size() * 4));
  for (std::size_t i = 0; i < raw.size(); ++i) {
    EXPECT_EQ(raw[i], semantic[i] | (std::uint32_t{instance[i]} << 16)) << i;
  }
}

TEST(KittiLabels, WithoutInstancesWritesZero) {
  TempDir tmp;
  write_labels(tmp / "a.label", {10, 252});
  const Labels back = read_labels(tmp / "a.label");
  EXPECT_EQ(back.semantic, (std::vector<std::uint16_t>{10, 252}));
  EXPECT_EQ(back.instance, (std::vector<std::uint16_t>{0, 0}));
  write_labels(tmp / "b.label", back);
  EXPECT_EQ(read_labels(tmp / "b.label").semantic, back.semantic);
}

TEST(KittiLabels, Errors) {
  TempDir tmp;
  const fs::path cut = tmp / "cut.label";
  write_raw(cut, 4 * 5 + 2);
  expect_error<FormatError>([&] { read_labels(cut); }, {cut.string(), "multiple of 4"});

  const fs::path ok = tmp / "ok.label";
  write_labels(ok, {1, 2, 3});
  expect_error<FormatError>([&] { read_labels(ok, 4); }, {ok.string(), "3 labels for 4 points"});
  expect_error<FileError>([&] { read_labels(tmp / "none.label"); }, {"none.label"});
  expect_error<FormatError>([&] { write_labels(tmp / "x.label", {1, 2}, {1}); }, {"x.label"});
}

TEST(KittiLabels, MosMapping) {
  EXPECT_EQ(mos_class(0), MosClass::kUnlabeled);
  EXPECT_EQ(mos_class(1), MosClass::kUnlabeled);
  for (std::uint16_t id : {9, 10, 40, 44, 48, 50, 70, 80, 99, 250, 260, 1000}) {
    EXPECT_EQ(mos_class(id), MosClass::kStatic) << id;
  }
  for (std::uint16_t id = 251; id <= 259; ++id) EXPECT_EQ(mos_class(id), MosClass::kMoving) << id;
  EXPECT_EQ(mos_classes({0, 9, 252}),
            (std::vector<MosClass>{MosClass::kUnlabeled, MosClass::kStatic, MosClass::kMoving}));
  static_assert(static_cast<int>(MosClass::kMoving) == 2, "same numbering as the Python side");
}

TEST(KittiLabels, PredictionFiles) {
  TempDir tmp;
  const std::vector<std::uint16_t> expected = {9, 251, 9, 251};
  write_prediction(tmp / "a.label", std::vector<bool>{false, true, false, true});
  write_prediction(tmp / "b.label", std::vector<std::uint8_t>{0, 1, 0, 7});
  write_prediction(tmp / "c.label", std::vector<MosClass>{MosClass::kUnlabeled, MosClass::kMoving,
                                                          MosClass::kStatic, MosClass::kMoving});
  for (const char* name : {"a.label", "b.label", "c.label"}) {
    const Labels labels = read_labels(tmp / name);
    EXPECT_EQ(labels.semantic, expected) << name;
    EXPECT_EQ(labels.instance, std::vector<std::uint16_t>(4, 0)) << name;
  }
}

// ---------------------------------------------------------------- calibration and poses
TEST(KittiCalib, ReadsEntriesAndTr) {
  TempDir tmp;
  const fs::path path = tmp / "calib.txt";
  write_text(path, "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n\nTr: " + row12(kitti_tr()) + "\n");
  const Calibration calib = read_calib(path);
  EXPECT_EQ(calib.entries.size(), 2u);
  EXPECT_TRUE(calib.matrix("Tr").isApprox(kitti_tr(), 1e-15));
  EXPECT_TRUE(calib.matrix("P0").isIdentity());
  expect_error<FormatError>([&] { calib.matrix("P3"); }, {path.string(), "'P3:'"});
}

TEST(KittiCalib, Errors) {
  TempDir tmp;
  const fs::path path = tmp / "calib.txt";
  write_text(path, "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 1 2 x\n");
  expect_error<FormatError>([&] { read_calib(path); }, {path.string() + "':2:", "'x'"});
  write_text(path, "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n\n\nno colon here\n");
  expect_error<FormatError>([&] { read_calib(path); }, {path.string() + "':4:", "no colon here"});
  write_text(path, "P0: 1 0 0\n");
  expect_error<FormatError>([&] { read_calib(path).matrix("Tr"); }, {path.string(), "'Tr:'"});
  expect_error<FormatError>([&] { read_calib(path).matrix("P0"); }, {"3 numbers"});
  expect_error<FileError>([&] { read_calib(tmp / "none.txt"); }, {"none.txt"});
}

TEST(KittiPoses, LidarPosesFromCameraPoses) {
  TempDir tmp;
  std::mt19937 rng(7);
  const Eigen::Matrix4d tr = random_rigid(rng);
  std::vector<Eigen::Matrix4d> camera;
  std::string text;
  for (int i = 0; i < 5; ++i) {
    camera.push_back(random_rigid(rng));
    text += row12(camera.back()) + "\n";
  }
  write_text(tmp / "seq/calib.txt", "P0: " + row12(Eigen::Matrix4d::Identity()) +
                                        "\nTr: " + row12(tr) + "\n");
  write_text(tmp / "seq/poses.txt", text);

  const Poses poses = read_sequence_poses(tmp / "seq");
  ASSERT_EQ(poses.size(), 5u);
  EXPECT_TRUE(poses[0].matrix().isApprox(Eigen::Matrix4d::Identity(), 1e-12));
  for (int i = 0; i < 5; ++i) {
    const Eigen::Matrix4d expected = tr.inverse() * camera[0].inverse() * camera[i] * tr;
    EXPECT_TRUE(poses[i].matrix().isApprox(expected, 1e-12)) << i;
    EXPECT_EQ(poses[i].matrix().row(3), Eigen::RowVector4d(0, 0, 0, 1));
  }
  const auto raw = read_pose_matrices(tmp / "seq/poses.txt");
  ASSERT_EQ(raw.size(), 5u);
  EXPECT_TRUE(raw[3].isApprox(camera[3], 1e-15));

  // Without calib.txt, Tr = I.
  fs::remove(tmp / "seq/calib.txt");
  const Poses plain = read_sequence_poses(tmp / "seq");
  EXPECT_TRUE(plain[2].matrix().isApprox(camera[0].inverse() * camera[2], 1e-12));
}

TEST(KittiPoses, WriteThenReadGivesPosesRelativeToTheFirst) {
  TempDir tmp;
  std::mt19937 rng(11);
  Poses lidar;
  for (int i = 0; i < 4; ++i) lidar.emplace_back(random_rigid(rng));
  write_calib(tmp / "calib.txt", kitti_tr());
  write_poses(tmp / "poses.txt", lidar, kitti_tr());
  EXPECT_TRUE(read_calib(tmp / "calib.txt").matrix("Tr").isApprox(kitti_tr(), 1e-12));
  EXPECT_EQ(read_calib(tmp / "calib.txt").entries.count("P3"), 1u);
  const Poses back = read_sequence_poses(tmp.path());
  ASSERT_EQ(back.size(), 4u);
  for (int i = 0; i < 4; ++i) {
    const Eigen::Matrix4d expected = lidar[0].matrix().inverse() * lidar[i].matrix();
    EXPECT_TRUE(back[i].matrix().isApprox(expected, 1e-9)) << i << "\n" << back[i].matrix();
  }
}

TEST(KittiPoses, Errors) {
  TempDir tmp;
  const fs::path path = tmp / "poses.txt";
  write_text(path, row12(Eigen::Matrix4d::Identity()) + "\n1 2 3 4 5 6 7 8 9 10 11\n");
  expect_error<FormatError>([&] { read_poses(path, Eigen::Matrix4d::Identity()); },
                            {path.string() + "':2:", "12 numbers", "got 11"});
  write_text(path, row12(Eigen::Matrix4d::Identity()) + "\n1 2 3 4 5 6 7 8 9 10 11 twelve\n");
  expect_error<FormatError>([&] { read_poses(path, Eigen::Matrix4d::Identity()); },
                            {path.string() + "':2:", "'twelve'"});
  write_text(path, "\n");
  expect_error<FormatError>([&] { read_poses(path, Eigen::Matrix4d::Identity()); },
                            {path.string(), "no poses"});
  expect_error<FileError>([&] { read_sequence_poses(tmp / "nothing"); }, {"poses.txt"});
}

TEST(KittiTimes, RoundTripAndErrors) {
  TempDir tmp;
  const std::vector<double> times = {0.0, 0.1037359, 0.2073381, 1234.5};
  write_times(tmp / "times.txt", times);
  const std::vector<double> back = read_times(tmp / "times.txt");
  ASSERT_EQ(back.size(), times.size());
  for (std::size_t i = 0; i < times.size(); ++i) EXPECT_NEAR(back[i], times[i], 1e-6 * (1 + times[i]));
  write_text(tmp / "bad.txt", "0.0\n0.1 0.2\n");
  expect_error<FormatError>([&] { read_times(tmp / "bad.txt"); }, {"bad.txt':2:", "one number"});
  write_text(tmp / "bad.txt", "0.0\n+1e-1\n\nabc\n");
  expect_error<FormatError>([&] { read_times(tmp / "bad.txt"); }, {"bad.txt':4:", "'abc'"});
}

// ---------------------------------------------------------------- boxes
TEST(KittiBoxes, RoundTripAndPythonFormat) {
  TempDir tmp;
  std::vector<Box> boxes(3);
  boxes[0] = {ObjectClass::kCar, 0.9, true, {1.0, -2.5, -0.8}, {4.2, 1.8, 1.5}, 0.25};
  boxes[1] = {ObjectClass::kPedestrian, 1.0, false, {10.125, 3.0, -1.0}, {0.6, 0.7, 1.8}, -1.5};
  boxes[2] = {ObjectClass::kCyclist, 0.333333333, true, {-5, -6, -7}, {1.9, 0.6, 1.7}, 1.5707963};
  const fs::path path = tmp / "boxes/000007.txt";
  write_boxes(path, boxes);
  const std::string text = read_text(path);
  EXPECT_EQ(text.substr(0, text.find('\n')),
            "Car 0.900000 1 1.000000 -2.500000 -0.800000 4.200000 1.800000 1.500000 0.250000");

  const std::vector<Box> back = read_boxes(path);
  ASSERT_EQ(back.size(), 3u);
  for (std::size_t i = 0; i < 3; ++i) {
    EXPECT_EQ(back[i].cls, boxes[i].cls);
    EXPECT_EQ(back[i].moving, boxes[i].moving);
    EXPECT_NEAR(back[i].score, boxes[i].score, 1e-6);
    EXPECT_TRUE(back[i].center.isApprox(boxes[i].center, 1e-6));
    EXPECT_TRUE(back[i].size.isApprox(boxes[i].size, 1e-6));
    EXPECT_NEAR(back[i].yaw, boxes[i].yaw, 1e-6);
  }
  write_boxes(tmp / "none.txt", {});
  EXPECT_TRUE(read_boxes(tmp / "none.txt").empty());
}

TEST(KittiBoxes, ClassNames) {
  EXPECT_STREQ(class_name(ObjectClass::kPedestrian), "Pedestrian");
  EXPECT_EQ(parse_class("Cyclist"), ObjectClass::kCyclist);
  EXPECT_FALSE(parse_class("car").has_value());
  EXPECT_FALSE(parse_class("Truck").has_value());
}

TEST(KittiBoxes, BadLinesNameTheLine) {
  TempDir tmp;
  const fs::path path = tmp / "b.txt";
  const std::string good = "Car 1.0 0 0 0 0 4 2 1.5 0\n";
  const std::vector<std::pair<std::string, std::vector<std::string>>> cases = {
      {"Truck 1.0 0 0 0 0 4 2 1.5 0\n", {"Truck"}},
      {"Car 1.0 0 0 0 0 4 2 1.5\n", {"expected"}},
      {"Car 1.0 2 0 0 0 4 2 1.5 0\n", {"moving(0|1)"}},
      {"Car 1.0 1 0 0 zero 4 2 1.5 0\n", {"'zero'"}},
      {"Car high 1 0 0 0 4 2 1.5 0\n", {"'high'"}},
  };
  for (const auto& [line, parts] : cases) {
    write_text(path, good + "\n" + line);
    std::vector<std::string> expected = {path.string() + "':3:"};
    expected.insert(expected.end(), parts.begin(), parts.end());
    try {
      read_boxes(path);
      ADD_FAILURE() << "accepted: " << line;
    } catch (const FormatError& e) {
      for (const std::string& part : expected) {
        EXPECT_NE(std::string(e.what()).find(part), std::string::npos) << e.what();
      }
    }
  }
  expect_error<FileError>([&] { read_boxes(tmp / "absent.txt"); }, {"absent.txt"});
}

// ---------------------------------------------------------------- sequence folders
TEST(KittiSequenceFolder, ListsScansSortedAndOpens) {
  TempDir tmp;
  const fs::path seq = tmp / "sequences/00";
  for (int i : {2, 0, 1}) write_scan(seq / "velodyne" / (frame_name(i) + ".bin"), random_points(10 + i, i));
  write_text(seq / "velodyne/readme.txt", "not a scan");
  fs::create_directories(seq / "velodyne/sub.bin");  // a folder, not a scan
  std::string poses;
  for (int i = 0; i < 3; ++i) poses += row12(Eigen::Matrix4d::Identity()) + "\n";
  write_text(seq / "poses.txt", poses);
  write_times(seq / "times.txt", {0.0, 0.1, 0.2});
  write_labels(seq / "labels/000001.label", std::vector<std::uint16_t>(11, 40));

  const std::vector<fs::path> scans = list_scans(seq);
  ASSERT_EQ(scans.size(), 3u);
  EXPECT_EQ(scans[0].filename(), "000000.bin");
  EXPECT_EQ(scans[2].filename(), "000002.bin");

  const KittiSequence s = open_sequence(seq);
  EXPECT_EQ(s.size(), 3u);
  EXPECT_EQ(s.frames, (std::vector<std::string>{"000000", "000001", "000002"}));
  EXPECT_TRUE(s.has_poses());
  EXPECT_TRUE(s.pose(2).matrix().isIdentity(1e-12));
  EXPECT_NEAR(s.time(2), 0.2, 1e-9);
  EXPECT_EQ(read_scan(s.scan_path(1)).rows(), 11);
  EXPECT_TRUE(s.has_labels(1));
  EXPECT_FALSE(s.has_labels(0));
  EXPECT_EQ(s.label_path(1), seq / "labels/000001.label");
  EXPECT_EQ(s.box_path(2), seq / "boxes/000002.txt");
  EXPECT_EQ(frame_name(42), "000042");
}

TEST(KittiSequenceFolder, PartialFolderIndexesPosesByFrameNumber) {
  TempDir tmp;
  const fs::path seq = tmp / "seq";
  for (int i : {3, 4}) write_scan(seq / "velodyne" / (frame_name(i) + ".bin"), random_points(5, i));
  std::string poses;
  for (int i = 0; i < 6; ++i) {
    Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
    m(0, 3) = i;
    poses += row12(m) + "\n";
  }
  write_text(seq / "poses.txt", poses);
  const KittiSequence s = open_sequence(seq);
  EXPECT_TRUE(s.frames_are_indices);
  EXPECT_NEAR(s.pose(0).translation().x(), 3.0, 1e-12);
  EXPECT_NEAR(s.pose(1).translation().x(), 4.0, 1e-12);
  EXPECT_NEAR(s.time(1), 0.4, 1e-12);  // no times.txt: 0.1 s a scan number
}

TEST(KittiSequenceFolder, Errors) {
  TempDir tmp;
  expect_error<FileError>([&] { list_scans(tmp.path()); }, {tmp.path().string(), "velodyne"});
  fs::create_directories(tmp / "velodyne");
  expect_error<FileError>([&] { open_sequence(tmp.path()); }, {"no .bin scans"});
  for (int i = 0; i < 3; ++i) write_scan(tmp / "velodyne" / (frame_name(i) + ".bin"), random_points(3, i));
  write_text(tmp / "poses.txt", row12(Eigen::Matrix4d::Identity()) + "\n" +
                                    row12(Eigen::Matrix4d::Identity()) + "\n");
  expect_error<FormatError>([&] { open_sequence(tmp.path()); },
                            {(tmp / "poses.txt").string(), "2 poses for 3 scans"});
  write_text(tmp / "poses.txt", row12(Eigen::Matrix4d::Identity()) + "\n" +
                                    row12(Eigen::Matrix4d::Identity()) + "\n" +
                                    row12(Eigen::Matrix4d::Identity()) + "\n");
  write_times(tmp / "times.txt", {0.0, 0.1});
  expect_error<FormatError>([&] { open_sequence(tmp.path()); },
                            {(tmp / "times.txt").string(), "2 times for 3 scans"});
  fs::remove(tmp / "poses.txt");
  fs::remove(tmp / "times.txt");
  const KittiSequence s = open_sequence(tmp.path());
  EXPECT_FALSE(s.has_poses());
  EXPECT_THROW(s.pose(0), FileError);
}

// ---------------------------------------------------------------- real SemanticKITTI data
fs::path shared_data_dir() {
  if (const char* env = std::getenv("INSMOS_SHARED_DATA")) return env;
#ifdef INSMOS_SHARED_DATA_DIR
  return INSMOS_SHARED_DATA_DIR;
#else
  return {};
#endif
}

class RealKitti : public ::testing::Test {
 protected:
  void SetUp() override {
    seq_ = shared_data_dir() / "semantickitti_seq00_0-39/sequences/00";
    if (!fs::is_directory(seq_ / "velodyne")) {
      GTEST_SKIP() << "no real data at " << seq_ << " (set INSMOS_SHARED_DATA)";
    }
  }
  fs::path seq_;
};

TEST_F(RealKitti, Sequence00Scans0To39) {
  const KittiSequence s = open_sequence(seq_);
  ASSERT_EQ(s.size(), 40u);
  ASSERT_EQ(s.poses.size(), 40u);
  ASSERT_EQ(s.times.size(), 40u);
  EXPECT_LT((s.pose(0).matrix() - Eigen::Matrix4d::Identity()).cwiseAbs().maxCoeff(), 1e-9);
  for (std::size_t i = 0; i < s.size(); ++i) {
    const PointsXYZI points = read_scan(s.scan_path(i));
    EXPECT_GE(points.rows(), 113000) << s.frames[i];
    EXPECT_LE(points.rows(), 125000) << s.frames[i];
    EXPECT_TRUE(points.allFinite()) << s.frames[i];
    if (i > 0) {
      EXPECT_GT(s.time(i), s.time(i - 1));
    }
  }
  // The car drives forward about 1 m a scan at the start of sequence 00 (x ahead in LiDAR frame).
  const double forward = s.pose(39).translation().x();
  EXPECT_GT(forward, 10.0);
  EXPECT_LT(forward, 60.0);
  EXPECT_LT(std::abs(s.pose(39).translation().z()), 2.0);
}

TEST_F(RealKitti, LabelsOfScans0To2) {
  const KittiSequence s = open_sequence(seq_);
  for (std::size_t i = 0; i < 3; ++i) {
    ASSERT_TRUE(s.has_labels(i));
    const PointsXYZI points = read_scan(s.scan_path(i));
    const Labels labels = read_labels(s.label_path(i), static_cast<std::size_t>(points.rows()));
    ASSERT_EQ(labels.size(), static_cast<std::size_t>(points.rows()));
    std::size_t moving = 0;
    for (std::uint16_t id : labels.semantic) {
      if (mos_class(id) == MosClass::kMoving) {
        ++moving;
        EXPECT_EQ(id, 255);  // the only moving object: one motorcyclist
      }
    }
    EXPECT_GT(moving, 20u) << s.frames[i];
    EXPECT_LT(moving, 200u) << s.frames[i];
  }
  EXPECT_FALSE(s.has_labels(3));
}

TEST(RealKittiSingleFrame, MovingCarAndPerson) {
  const fs::path dir = shared_data_dir() / "semantickitti_single_frame";
  if (!fs::exists(dir / "velodyne/000000.bin")) GTEST_SKIP() << "no real data at " << dir;
  const PointsXYZI points = read_scan(dir / "velodyne/000000.bin");
  EXPECT_EQ(points.rows(), 123389);
  const Labels labels = read_labels(dir / "labels/000000.label", points.rows());
  std::size_t car = 0, person = 0;
  for (std::uint16_t id : labels.semantic) {
    car += id == 252;
    person += id == 254;
  }
  EXPECT_EQ(car, 990u);
  EXPECT_EQ(person, 138u);
}

}  // namespace
}  // namespace insmos
