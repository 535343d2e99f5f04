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

set(PERM_FUZZ_TIME 8 CACHE STRING "seconds each fuzz test runs")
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

foreach(t ${PERM_FUZZ_TARGETS})
  set(work ${CMAKE_CURRENT_BINARY_DIR}/work/${t})
  file(MAKE_DIRECTORY ${work})
  add_test(NAME fuzz_${t}
           COMMAND ${PERM_FUZZ_BIN}/fuzz_${t} -max_total_time=${PERM_FUZZ_TIME} -rss_limit_mb=1024
                   -malloc_limit_mb=512 -timeout=10 -print_final_stats=1 -artifact_prefix=${work}/
                   ${work} ${CMAKE_CURRENT_SOURCE_DIR}/corpus/${t}
           WORKING_DIRECTORY ${work})
  set_tests_properties(fuzz_${t} PROPERTIES TIMEOUT 120 LABELS fuzz)
endforeach()
