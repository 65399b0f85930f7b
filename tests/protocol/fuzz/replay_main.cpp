// Replays corpus files through the fuzz target's checks without libFuzzer, so that ordinary ctest runs
// (host compiler, no sanitizers) also enforce the decoder invariants on the seed corpus:
//   emass_fuzz_replay DIR_OR_FILE...
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <vector>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size);

int main(int argc, char** argv) {
  namespace fs = std::filesystem;
  size_t files = 0, bytes = 0;
  for (int i = 1; i < argc; ++i) {
    std::vector<fs::path> paths;
    if (fs::is_directory(argv[i])) {
      for (const auto& e : fs::directory_iterator(argv[i]))
        if (e.is_regular_file()) paths.push_back(e.path());
    } else if (fs::is_regular_file(argv[i])) {
      paths.push_back(argv[i]);
    } else {
      std::fprintf(stderr, "emass_fuzz_replay: no such file or directory: %s\n", argv[i]);
      return 2;
    }
    for (const fs::path& p : paths) {
      std::ifstream f(p, std::ios::binary);
      std::vector<uint8_t> data((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
      LLVMFuzzerTestOneInput(data.data(), data.size());  // aborts on a violated invariant
      ++files;
      bytes += data.size();
    }
  }
  if (files == 0) {
    std::fprintf(stderr, "emass_fuzz_replay: no input files\n");
    return 2;
  }
  std::printf("emass_fuzz_replay: %zu inputs, %zu bytes, all invariants held\n", files, bytes);
  return 0;
}
