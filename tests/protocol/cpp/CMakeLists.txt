# GoogleTest tests of protocol/cpp on the host, plus the AVR compile/size check of the same sources.
add_executable(emass_protocol_tests
  test_main.cpp json_reader.cpp test_support.cpp test_codecs.cpp
  test_frame.cpp test_messages.cpp test_vectors.cpp)
set_target_properties(emass_protocol_tests PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_link_libraries(emass_protocol_tests PRIVATE emass_protocol GTest::gtest)
set(EMASS_VECTORS_DIR ${CMAKE_SOURCE_DIR}/protocol/vectors)
target_compile_definitions(emass_protocol_tests PRIVATE EMASS_VECTORS_DIR="${EMASS_VECTORS_DIR}")

# Unit tests of the library against reference implementations, and the shared-vector tests, as two ctest
# entries so a missing/changed vectors directory is reported on its own.
add_test(NAME protocol_cpp_unit
         COMMAND emass_protocol_tests --gtest_filter=-Vectors.* --vectors-dir=${EMASS_VECTORS_DIR})
add_test(NAME protocol_cpp_vectors
         COMMAND emass_protocol_tests --gtest_filter=Vectors.* --vectors-dir=${EMASS_VECTORS_DIR})
set_tests_properties(protocol_cpp_unit protocol_cpp_vectors PROPERTIES TIMEOUT 60)

# The same sources with avr-g++ -Os for the ATmega2560: must compile warning-free and fit the budget.
add_test(NAME protocol_cpp_avr_build
         COMMAND ${CMAKE_SOURCE_DIR}/protocol/cpp/avr_check.sh ${CMAKE_CURRENT_BINARY_DIR}/avr)
set_tests_properties(protocol_cpp_avr_build PROPERTIES TIMEOUT 120)

# The same probe program on the host and on the ATmega2560 (simavr): outputs must be identical.
add_executable(emass_avr_probe_host avr_probe.cpp)
target_link_libraries(emass_avr_probe_host PRIVATE emass_protocol)
add_test(NAME protocol_cpp_avr_vs_host
         COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/avr_probe_check.sh $<TARGET_FILE:emass_avr_probe_host>
                 ${CMAKE_CURRENT_BINARY_DIR}/avr_probe)
set_tests_properties(protocol_cpp_avr_vs_host PROPERTIES TIMEOUT 180)

# Host throughput figures (not a test): build/host/tests/protocol/cpp/emass_protocol_bench --out FILE.json
add_executable(emass_protocol_bench bench_decoder.cpp)
set_target_properties(emass_protocol_bench PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_link_libraries(emass_protocol_bench PRIVATE emass_protocol)

# The libFuzzer target's invariants replayed on the seed corpus with the ordinary compiler.
add_executable(emass_fuzz_replay ${CMAKE_CURRENT_SOURCE_DIR}/../fuzz/fuzz_frame_decoder.cpp
                                 ${CMAKE_CURRENT_SOURCE_DIR}/../fuzz/replay_main.cpp)
set_target_properties(emass_fuzz_replay PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
target_link_libraries(emass_fuzz_replay PRIVATE emass_protocol)
add_test(NAME protocol_cpp_fuzz_corpus_replay
         COMMAND emass_fuzz_replay ${CMAKE_SOURCE_DIR}/protocol/vectors/corpus)
set_tests_properties(protocol_cpp_fuzz_corpus_replay PROPERTIES TIMEOUT 60)

# stdin/stdout front end of the decoder for the Python-vs-C++ differential test (test_cpp_python_differential.py).
add_executable(emass_decode_stream decode_stream_main.cpp)
target_link_libraries(emass_decode_stream PRIVATE emass_protocol)
