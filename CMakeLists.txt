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
option(PERM_NATIVE_ARCH "Compile with -march=native" ON)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(OpenMP REQUIRED COMPONENTS CXX)
find_package(nlohmann_json 3 REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(FFTW3F REQUIRED IMPORTED_TARGET fftw3f)
find_package(PNG REQUIRED)

# The interpreter the module is built for: Debian's /usr/bin/python3 (3.11), the same one Debian's Blender
# 3.4.1 embeds. The pyenv python3 on PATH is a different build and must not be picked up.
set(PERM_PYTHON_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "Python the module is built for")

set(PERM_WARNINGS -Wall -Wextra -Wno-unused-parameter)
if(PERM_NATIVE_ARCH)
  set(PERM_ARCH_FLAGS -march=native)
endif()

enable_testing()
add_subdirectory(native)
