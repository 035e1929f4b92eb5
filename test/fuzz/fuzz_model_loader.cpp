// libFuzzer target: the model loader (NAME.json + the .safetensors it names). Allowed outcome
// for a bad model: a ModelError (its message names the file and field). Anything else that
// escapes (a json type_error, std::bad_alloc from a claimed shape, ...), a crash, a leak or
// undefined behaviour is a finding.
//
// Input: the .json text, a NUL byte, then the .safetensors bytes; both are written to a
// private temporary folder as m.json and m.safetensors (corpus/model_loader holds a minimal
// valid model; scripts/fuzz_seeds.py writes it).
#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <string>

#include "insmos/model.hpp"

namespace {

std::string temp_dir() {
  static const std::string dir = [] {
    const char* base = std::getenv("TMPDIR");
    std::string pattern = std::string(base && *base ? base : "/tmp") + "/insmos_fuzz_model_XXXXXX";
    if (!mkdtemp(pattern.data())) {
      std::perror("mkdtemp");
      std::abort();
    }
    return pattern;
  }();
  return dir;
}

void write(const std::string& path, const std::uint8_t* data, std::size_t size) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(size));
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const auto* nul = static_cast<const std::uint8_t*>(std::memchr(data, 0, size));
  const std::size_t json_size = nul ? static_cast<std::size_t>(nul - data) : size;
  const std::string dir = temp_dir();
  write(dir + "/m.json", data, json_size);
  const std::size_t st_offset = nul ? json_size + 1 : size;
  write(dir + "/m.safetensors", data + st_offset, size - st_offset);
  try {
    const insmos::Model model(dir + "/m.json");
    // A model that loads is whole: every tensor the architecture needs is there.
    for (const auto& [name, shape] : insmos::expected_tensors(model.config())) {
      if (model.tensor(name).shape != shape) std::abort();
    }
  } catch (const insmos::ModelError&) {
  }
  return 0;
}
