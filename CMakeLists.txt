# Host build of the C++ parts: the protocol library and the firmware's portable core, with GoogleTest.
cmake_minimum_required(VERSION 3.20)
project(emass_host CXX C)
set(CMAKE_CXX_STANDARD 11)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
add_compile_options(-Wall -Wextra -Werror=return-type)
enable_testing()
find_package(GTest REQUIRED)

foreach(sub protocol/cpp tests/protocol/cpp firmware_arduino/core tests/firmware)
  if(EXISTS ${CMAKE_SOURCE_DIR}/${sub}/CMakeLists.txt)
    add_subdirectory(${sub} ${CMAKE_BINARY_DIR}/${sub})
  endif()
endforeach()
