// What the benchmark tools (bench_network, bench_sequence, bench_deskew) share: their
// comma-separated options and the machine's load, which every benchmark prints beside its figures.
#pragma once

#include <fstream>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

namespace insmos::tools {

/// "1,2,4" -> {1, 2, 4}; nullopt when an item is not an integer.
inline std::optional<std::vector<int>> parse_int_list(const std::string& s) {
  std::vector<int> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    try {
      size_t used = 0;
      out.push_back(std::stoi(item, &used));
      if (used != item.size()) return std::nullopt;
    } catch (const std::logic_error&) {  // std::invalid_argument, std::out_of_range
      return std::nullopt;
    }
  }
  return out;
}

/// "on", "off" or "on,off" (in any order) -> the modes in that order; nullopt for anything else.
inline std::optional<std::vector<bool>> parse_on_off(const std::string& s) {
  std::vector<bool> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    if (item != "on" && item != "off") return std::nullopt;
    out.push_back(item == "on");
  }
  return out;
}

/// The 1, 5 and 15 minute load averages of /proc/loadavg ("unknown" where it cannot be read).
inline std::string load_average() {
  std::ifstream f("/proc/loadavg");
  std::string a, b, c;
  f >> a >> b >> c;
  return c.empty() ? "unknown" : a + " " + b + " " + c;
}

}  // namespace insmos::tools
