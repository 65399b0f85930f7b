# emass_protocol: the C++ protocol library (SPEC.md), built for the host; the same sources are compiled for
# the ATmega2560 by avr_check.sh (a ctest test in tests/protocol/cpp).
add_library(emass_protocol STATIC emass_crc.cpp emass_frame.cpp emass_messages.cpp)
target_include_directories(emass_protocol PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
# What the firmware can rely on: no exceptions, no RTTI, warnings as errors for the library itself.
target_compile_options(emass_protocol PRIVATE -fno-exceptions -fno-rtti -Wall -Wextra -Wpedantic -Werror
                       -Wconversion -Wno-sign-conversion)
