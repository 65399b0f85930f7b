# emass_fw_core: the firmware's portable core (estimator, laws, safety, command handling) built for the host,
# so that tests/firmware can exercise exactly the sources that firmware_arduino/Makefile compiles for the AVR.
add_library(emass_fw_core STATIC
  fw_coil_guard.cpp fw_device.cpp fw_estimator.cpp fw_gates.cpp fw_laws.cpp fw_params.cpp fw_tilt.cpp)
target_include_directories(emass_fw_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(emass_fw_core PUBLIC emass_protocol)
# What the AVR build can afford: no exceptions, no RTTI; warnings as errors on our own code.
target_compile_options(emass_fw_core PRIVATE -fno-exceptions -fno-rtti -Wall -Wextra -Werror -Wno-missing-field-initializers)
