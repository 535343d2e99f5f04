# Perm Hair: one build for the native library, the Python module, the CLI, tests and benchmarks.
cmake_minimum_required(VERSION 3.20)
project(perm_hair VERSION 0.1.0 LANGUAGES C CXX)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

option(PERM_BUILD_PYTHON "Build the pybind11 module 'perm'" ON)
option(PERM_BUILD_CLI "Build the 'perm' command-line tool" ON)
option(PERM_BUILD_TESTS "Build GoogleTest suites and register pytest" ON)
option(PERM_BUILD_BENCH "Build benchmarks (run on demand)" ON)
option(PERM_BUILD_FUZZ "Build libFuzzer targets with clang (separate sub-build)" ON)
option(PERM_NATIVE_ARCH "Compile with -march=native (local experiments only: the result runs on this CPU alone)" OFF)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(OpenMP REQUIRED COMPONENTS CXX)
find_package(nlohmann_json 3 REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(FFTW3F REQUIRED IMPORTED_TARGET fftw3f)
# FFTW linked statically where its static library is position-independent (Debian's is): the module then needs
# no libfftw3f on the user's machine (FFTW still picks its SIMD codelets at run time).
option(PERM_STATIC_FFTW "Link FFTW statically into the library" ON)
set(PERM_FFTW_TARGET PkgConfig::FFTW3F)
if(PERM_STATIC_FFTW)
  find_library(PERM_FFTW3F_STATIC NAMES libfftw3f.a HINTS ${FFTW3F_LIBRARY_DIRS})
  if(PERM_FFTW3F_STATIC)
    add_library(perm_fftw3f_static STATIC IMPORTED)
    set_target_properties(perm_fftw3f_static PROPERTIES IMPORTED_LOCATION ${PERM_FFTW3F_STATIC}
                          INTERFACE_INCLUDE_DIRECTORIES "${FFTW3F_INCLUDE_DIRS}" INTERFACE_LINK_LIBRARIES m)
    set(PERM_FFTW_TARGET perm_fftw3f_static)
  else()
    message(STATUS "libfftw3f.a not found: FFTW is linked dynamically")
  endif()
endif()
find_package(PNG REQUIRED)
find_package(ZLIB REQUIRED)  # .npz members (inflate, crc32)

# The interpreter the module is built for: Debian's /usr/bin/python3 (3.11), the same one Debian's Blender
# 3.4.1 embeds. The pyenv python3 on PATH is a different build and must not be picked up.
set(PERM_PYTHON_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "Python the module is built for")

set(PERM_WARNINGS -Wall -Wextra -Wno-unused-parameter)
# Portable by default: everything is built for a baseline CPU (x86-64-v2: SSE4.2, POPCNT; 2009 on), and the hot
# kernels (native/src/cpu) once more for AVX2+FMA and AVX-512, chosen at run time from the CPU.
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
  set(PERM_X86_64 ON)
endif()
if(PERM_NATIVE_ARCH)
  set(PERM_ARCH_FLAGS -march=native)
elseif(PERM_X86_64 AND NOT MSVC)
  set(PERM_ARCH_FLAGS -march=x86-64-v2)
endif()

enable_testing()
add_subdirectory(native)
