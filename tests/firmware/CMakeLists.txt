# GoogleTest tests of the firmware's portable core (firmware_arduino/core) on the host, and the AVR build +
# size budget of the firmware itself (the same sources compiled by avr-g++ for the ATmega2560).
add_executable(emass_fw_tests
  fw_test_support.cpp test_params.cpp test_gates.cpp test_estimator.cpp test_laws.cpp test_coil_guard.cpp
  test_tilt.cpp test_device.cpp test_vectors.cpp test_closed_loop.cpp test_coil_record.cpp
  ${CMAKE_SOURCE_DIR}/tests/protocol/cpp/json_reader.cpp)
set_target_properties(emass_fw_tests PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_include_directories(emass_fw_tests PRIVATE ${CMAKE_SOURCE_DIR}/tests/protocol/cpp)
target_link_libraries(emass_fw_tests PRIVATE emass_fw_core GTest::gtest GTest::gtest_main)
target_compile_definitions(emass_fw_tests PRIVATE EMASS_VECTORS_DIR="${CMAKE_SOURCE_DIR}/protocol/vectors")

add_test(NAME firmware_core COMMAND emass_fw_tests)
set_tests_properties(firmware_core PROPERTIES TIMEOUT 60)

# The AVR build and the 50% flash/RAM budget, in a separate build directory so as not to disturb
# firmware_arduino/build (which `make firmware` owns).
add_test(NAME firmware_avr_build_size
         COMMAND make -s -C ${CMAKE_SOURCE_DIR}/firmware_arduino BUILD=${CMAKE_CURRENT_BINARY_DIR}/avr all size-check)
set_tests_properties(firmware_avr_build_size PROPERTIES TIMEOUT 120)
