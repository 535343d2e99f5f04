# Standalone clang build of the libFuzzer targets: compiles only the reader sources they need, with
# -fsanitize=fuzzer,address,undefined. Driven by ../CMakeLists.txt through ExternalProject_Add; can also be
# configured by hand:  cmake -S native/fuzz/standalone -B build-fuzz -DCMAKE_CXX_COMPILER=clang++ -DPERM_ROOT=$PWD
cmake_minimum_required(VERSION 3.20)
project(perm_fuzz LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()
if(NOT PERM_ROOT)
  get_filename_component(PERM_ROOT ${CMAKE_CURRENT_SOURCE_DIR}/../../.. ABSOLUTE)
endif()
set(SRC ${PERM_ROOT}/native/src)
set(SAN -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer)

# The atomic file writer (perm/file.h), used by every library below that writes.
add_library(perm_fuzz_file STATIC ${SRC}/io/file.cpp)
target_include_directories(perm_fuzz_file PUBLIC ${PERM_ROOT}/native/include)
target_compile_options(perm_fuzz_file PUBLIC ${SAN})
target_link_options(perm_fuzz_file PUBLIC ${SAN})

# Library code: instrumented for coverage (fuzzer-no-link) and sanitizers.
set(PERM_FUZZ_LIB_SOURCES
  ${SRC}/hair/strands.cpp ${SRC}/hair/memory.cpp
  ${SRC}/io/hair_io.cpp ${SRC}/io/hair_data.cpp ${SRC}/io/hair_cy.cpp ${SRC}/io/hair_ply.cpp
  ${SRC}/io/hair_obj.cpp ${SRC}/io/hair_bin.cpp ${SRC}/io/hair_npy.cpp ${SRC}/io/hair_usd.cpp ${SRC}/io/roots_txt.cpp
  ${SRC}/io/frame.cpp)
find_package(ZLIB REQUIRED)
add_library(perm_fuzz_io STATIC ${PERM_FUZZ_LIB_SOURCES})
target_include_directories(perm_fuzz_io PUBLIC ${PERM_ROOT}/native/include ${SRC})
target_compile_options(perm_fuzz_io PUBLIC ${SAN} PRIVATE -fsanitize=fuzzer-no-link)
target_link_options(perm_fuzz_io PUBLIC ${SAN})
target_link_libraries(perm_fuzz_io PUBLIC perm_fuzz_file ZLIB::ZLIB)

set(PERM_FUZZ_TARGETS data hair ply obj bin npy npz usda roots safetensors style)

# Model/codec container and groom style readers.
find_package(nlohmann_json 3 REQUIRED)
add_library(perm_fuzz_st STATIC ${SRC}/io/safetensors.cpp ${SRC}/groom/style.cpp)
target_include_directories(perm_fuzz_st PUBLIC ${PERM_ROOT}/native/include ${SRC})
target_compile_options(perm_fuzz_st PUBLIC ${SAN} PRIVATE -fsanitize=fuzzer-no-link)
target_link_options(perm_fuzz_st PUBLIC ${SAN})
target_link_libraries(perm_fuzz_st PUBLIC perm_fuzz_file)
target_link_libraries(perm_fuzz_st PUBLIC nlohmann_json::nlohmann_json)

# Readers owned by the scalp area: fuzzed once their sources exist.
if(EXISTS ${SRC}/scalp/mesh_obj.cpp)
  add_library(perm_fuzz_mesh STATIC ${SRC}/scalp/mesh_obj.cpp)
  target_include_directories(perm_fuzz_mesh PUBLIC ${PERM_ROOT}/native/include ${SRC})
  target_compile_options(perm_fuzz_mesh PUBLIC ${SAN} PRIVATE -fsanitize=fuzzer-no-link)
  target_link_options(perm_fuzz_mesh PUBLIC ${SAN})
  target_link_libraries(perm_fuzz_mesh PUBLIC perm_fuzz_file)
  list(APPEND PERM_FUZZ_TARGETS mesh_obj)
endif()
if(EXISTS ${SRC}/io/image_png.cpp)
  find_package(PNG REQUIRED)
  add_library(perm_fuzz_png STATIC ${SRC}/io/image_png.cpp)
  target_include_directories(perm_fuzz_png PUBLIC ${PERM_ROOT}/native/include ${SRC})
  target_compile_options(perm_fuzz_png PUBLIC ${SAN} PRIVATE -fsanitize=fuzzer-no-link)
  target_link_options(perm_fuzz_png PUBLIC ${SAN})
  target_link_libraries(perm_fuzz_png PUBLIC perm_fuzz_file)
  target_link_libraries(perm_fuzz_png PUBLIC PNG::PNG)
  list(APPEND PERM_FUZZ_TARGETS png)
endif()

# Model files: the whole model stack (nn, model, codec) plus what the scalp map pulls in.
if(EXISTS ${SRC}/model/perm.cpp)
  find_package(PNG REQUIRED)
  find_package(PkgConfig REQUIRED)
  pkg_check_modules(FFTW3F REQUIRED IMPORTED_TARGET fftw3f)
  find_package(Eigen3 3.3 REQUIRED NO_MODULE)
  # The kernels (src/cpu) at the compiler's default flags: one set is enough for reading files.
  file(GLOB PERM_FUZZ_MODEL_SOURCES CONFIGURE_DEPENDS ${SRC}/nn/*.cpp ${SRC}/model/*.cpp ${SRC}/codec/*.cpp ${SRC}/scalp/*.cpp
       ${SRC}/hair/*.cpp ${SRC}/io/*.cpp ${SRC}/texture/*.cpp ${SRC}/cpu/dispatch.cpp ${SRC}/cpu/omp_env.cpp ${SRC}/cpu/kernels_generic.cpp)
  add_library(perm_fuzz_model STATIC ${PERM_FUZZ_MODEL_SOURCES})
  target_include_directories(perm_fuzz_model PUBLIC ${PERM_ROOT}/native/include ${SRC})
  target_compile_definitions(perm_fuzz_model PRIVATE PERM_VERSION="fuzz" PERM_KERNELS_GENERIC_ONLY=1)
  target_compile_options(perm_fuzz_model PUBLIC ${SAN} PRIVATE -fsanitize=fuzzer-no-link -Wno-unknown-pragmas)
  target_link_options(perm_fuzz_model PUBLIC ${SAN})
  target_link_libraries(perm_fuzz_model PUBLIC Eigen3::Eigen PkgConfig::FFTW3F PNG::PNG nlohmann_json::nlohmann_json)
  list(APPEND PERM_FUZZ_TARGETS model)
endif()

foreach(t ${PERM_FUZZ_TARGETS})
  add_executable(fuzz_${t} ${CMAKE_CURRENT_SOURCE_DIR}/../fuzz_${t}.cpp)
  target_compile_options(fuzz_${t} PRIVATE -fsanitize=fuzzer)
  target_link_options(fuzz_${t} PRIVATE -fsanitize=fuzzer)
  target_link_libraries(fuzz_${t} PRIVATE perm_fuzz_io)
  if(t STREQUAL "mesh_obj")
    target_link_libraries(fuzz_${t} PRIVATE perm_fuzz_mesh)
  elseif(t STREQUAL "png")
    target_link_libraries(fuzz_${t} PRIVATE perm_fuzz_png)
  elseif(t STREQUAL "model")
    target_link_libraries(fuzz_${t} PRIVATE perm_fuzz_model)
  elseif(t STREQUAL "safetensors" OR t STREQUAL "style")
    target_link_libraries(fuzz_${t} PRIVATE perm_fuzz_st)
  endif()
endforeach()
