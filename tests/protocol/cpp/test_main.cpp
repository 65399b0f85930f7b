// GoogleTest main that takes --vectors-dir=PATH (passed by ctest) for the shared vectors.
#include <gtest/gtest.h>

#include <cstring>

#include "test_support.h"

int main(int argc, char** argv) {
  testing::InitGoogleTest(&argc, argv);
  for (int i = 1; i < argc; ++i) {
    const char* prefix = "--vectors-dir=";
    if (std::strncmp(argv[i], prefix, std::strlen(prefix)) == 0) emass_test::set_vectors_dir(argv[i] + std::strlen(prefix));
  }
  return RUN_ALL_TESTS();
}
