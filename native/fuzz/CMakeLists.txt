# libFuzzer targets for every reader. The main build is GCC; the fuzzers need clang (libFuzzer + ASan +
# UBSan), so they are built as a separate CMake project (standalone/) through ExternalProject, and each one
# is registered as a ctest test that fuzzes for a few seconds from its committed seed corpus
# (corpus/<target>/, read-only; new inputs go to the build tree).
include(ExternalProject)

find_program(PERM_FUZZ_CXX NAMES clang++-14 clang++ DOC "clang++ used for the libFuzzer targets")
if(NOT PERM_FUZZ_CXX)
  message(WARNING "PERM_BUILD_FUZZ: no clang++ found; fuzzers are not built")
  return()
endif()

# Seconds each fuzz test runs, chosen at configure time: -DPERM_FUZZ_TIME=N, else $PERM_FUZZ_TIME, else 30 when
# CI=true (14 targets x 22 s more on 2 cores: ~2.5 min of wall time over the local default), else 8. Empty (the
# default) means "decide at every configure", so a build tree configured once under CI does not keep CI's time.
get_property(_perm_fuzz_doc CACHE PERM_FUZZ_TIME PROPERTY HELPSTRING)
if(_perm_fuzz_doc STREQUAL "seconds each fuzz test runs")
  unset(PERM_FUZZ_TIME CACHE)  # the fixed 8 s an older build tree cached would otherwise override CI's choice
endif()
set(PERM_FUZZ_TIME "" CACHE STRING "seconds each fuzz test runs (empty: $PERM_FUZZ_TIME, else 30 if CI=true, else 8)")
if(NOT PERM_FUZZ_TIME STREQUAL "")
  set(PERM_FUZZ_SECONDS ${PERM_FUZZ_TIME})
elseif(DEFINED ENV{PERM_FUZZ_TIME} AND NOT "$ENV{PERM_FUZZ_TIME}" STREQUAL "")
  set(PERM_FUZZ_SECONDS $ENV{PERM_FUZZ_TIME})
elseif("$ENV{CI}" STREQUAL "true")
  set(PERM_FUZZ_SECONDS 30)
else()
  set(PERM_FUZZ_SECONDS 8)
endif()
if(NOT PERM_FUZZ_SECONDS MATCHES "^[1-9][0-9]*$")
  message(FATAL_ERROR "PERM_FUZZ_TIME: expected a whole number of seconds >= 1, got '${PERM_FUZZ_SECONDS}'")
endif()
message(STATUS "fuzz tests: ${PERM_FUZZ_SECONDS} s per target")
# libFuzzer stops at -max_total_time; ctest's limit leaves room for loading the corpus and the final merge.
math(EXPR PERM_FUZZ_TEST_TIMEOUT "${PERM_FUZZ_SECONDS} * 2 + 120")
set(PERM_FUZZ_BIN ${CMAKE_CURRENT_BINARY_DIR}/standalone)
set(PERM_SRC ${PROJECT_SOURCE_DIR}/native/src)

set(PERM_FUZZ_TARGETS data hair ply obj bin npy npz usda roots safetensors style)
if(EXISTS ${PERM_SRC}/scalp/mesh_obj.cpp)
  list(APPEND PERM_FUZZ_TARGETS mesh_obj)
endif()
if(EXISTS ${PERM_SRC}/io/image_png.cpp)
  list(APPEND PERM_FUZZ_TARGETS png)
endif()
if(EXISTS ${PERM_SRC}/model/perm.cpp)
  list(APPEND PERM_FUZZ_TARGETS model)
endif()

set(PERM_FUZZ_BYPRODUCTS "")
foreach(t ${PERM_FUZZ_TARGETS})
  list(APPEND PERM_FUZZ_BYPRODUCTS ${PERM_FUZZ_BIN}/fuzz_${t})
endforeach()

ExternalProject_Add(perm_fuzzers
  SOURCE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/standalone
  BINARY_DIR ${PERM_FUZZ_BIN}
  CMAKE_ARGS -DCMAKE_CXX_COMPILER=${PERM_FUZZ_CXX} -DPERM_ROOT=${PROJECT_SOURCE_DIR}
             -DCMAKE_BUILD_TYPE=RelWithDebInfo
  BUILD_ALWAYS ON            # the sources live outside the sub-project: let its own build decide what changed
  INSTALL_COMMAND ""
  BUILD_BYPRODUCTS ${PERM_FUZZ_BYPRODUCTS}
  USES_TERMINAL_BUILD ON)

# The size limits: one allocation past 512 MB, or a process past 1 GB resident, is a fuzz failure (a reader must
# refuse a declared size it cannot hold before allocating it, not after).
set(PERM_FUZZ_LIMITS -rss_limit_mb=1024 -malloc_limit_mb=512)
foreach(t ${PERM_FUZZ_TARGETS})
  set(work ${CMAKE_CURRENT_BINARY_DIR}/work/${t})
  file(MAKE_DIRECTORY ${work})
  add_test(NAME fuzz_${t}
           COMMAND ${PERM_FUZZ_BIN}/fuzz_${t} -max_total_time=${PERM_FUZZ_SECONDS} ${PERM_FUZZ_LIMITS}
                   -timeout=10 -print_final_stats=1 -artifact_prefix=${work}/
                   ${work} ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${t}
           WORKING_DIRECTORY ${work})
  set_tests_properties(fuzz_${t} PROPERTIES TIMEOUT ${PERM_FUZZ_TEST_TIMEOUT} LABELS fuzz)
endforeach()

# The limits above must bite: run fuzz_npz with a 1 MB allocation limit on a seed that legitimately needs more
# (a deflated 2.4 MB array of zeros, corpus/npz/zeros_2mb.npz). libFuzzer must report the allocation as
# out-of-memory; if an allocator bypassed its malloc hooks (or the option were dropped), this test fails.
if(npz IN_LIST PERM_FUZZ_TARGETS)
  set(work ${CMAKE_CURRENT_BINARY_DIR}/work/limits)
  file(MAKE_DIRECTORY ${work})
  add_test(NAME fuzz_malloc_limit_is_enforced
           COMMAND ${PERM_FUZZ_BIN}/fuzz_npz -malloc_limit_mb=1 -rss_limit_mb=1024 -artifact_prefix=${work}/
                   ${CMAKE_CURRENT_SOURCE_DIR}/corpus/npz/zeros_2mb.npz
           WORKING_DIRECTORY ${work})
  set_tests_properties(fuzz_malloc_limit_is_enforced PROPERTIES TIMEOUT 60 LABELS fuzz
                       PASS_REGULAR_EXPRESSION "ERROR: libFuzzer: out-of-memory \\(malloc\\([0-9]+\\)\\)")
endif()
