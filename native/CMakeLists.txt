# The C++ library `perm`: one folder per area under src/, public headers under include/perm/.
file(GLOB_RECURSE PERM_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
add_library(perm STATIC ${PERM_SOURCES})
target_include_directories(perm PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(perm PUBLIC Eigen3::Eigen OpenMP::OpenMP_CXX PkgConfig::FFTW3F
                                  nlohmann_json::nlohmann_json PNG::PNG)
target_compile_options(perm PRIVATE ${PERM_WARNINGS} ${PERM_ARCH_FLAGS})
target_compile_definitions(perm PUBLIC PERM_VERSION="${PROJECT_VERSION}"
                                       PERM_SOURCE_DIR="${PROJECT_SOURCE_DIR}")

if(PERM_BUILD_CLI)
  add_subdirectory(cli)
endif()
if(PERM_BUILD_PYTHON)
  add_subdirectory(python)
endif()
if(PERM_BUILD_TESTS)
  add_subdirectory(tests)
endif()
if(PERM_BUILD_BENCH)
  add_subdirectory(bench)
endif()
if(PERM_BUILD_FUZZ)
  add_subdirectory(fuzz)
endif()
