# The C++ library `perm`: one folder per area under src/, public headers under include/perm/.
file(GLOB_RECURSE PERM_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
list(FILTER PERM_SOURCES EXCLUDE REGEX "/src/cpu/kernels_[a-z0-9_]+\\.cpp$")
add_library(perm STATIC ${PERM_SOURCES})

# The hot kernels, one object library per instruction set, each with its own -march (after the target's, so it
# wins over PERM_NATIVE_ARCH): see src/cpu/kernels.h. Without OpenMP: the kernels are serial.
if(PERM_X86_64)
  set(PERM_KERNEL_SETS x86_64_v2 x86_64_v3 x86_64_v4)
else()
  set(PERM_KERNEL_SETS generic)
endif()
foreach(set IN LISTS PERM_KERNEL_SETS)
  add_library(perm_kernels_${set} OBJECT ${CMAKE_CURRENT_SOURCE_DIR}/src/cpu/kernels_${set}.cpp)
  target_include_directories(perm_kernels_${set} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src/cpu)
  target_link_libraries(perm_kernels_${set} PRIVATE Eigen3::Eigen)
  string(REPLACE "_" "-" march ${set})
  if(PERM_X86_64 AND MSVC)
    set(march_flags "")
    if(set STREQUAL "x86_64_v3")
      set(march_flags /arch:AVX2)
    elseif(set STREQUAL "x86_64_v4")
      set(march_flags /arch:AVX512)
    endif()
  elseif(PERM_X86_64)
    # GCC 12's own AVX-512 intrinsics (_mm512_undefined_ps) trip -Wmaybe-uninitialized once inlined here.
    set(march_flags -march=${march} -mtune=generic -Wno-maybe-uninitialized)
  else()
    set(march_flags "")
  endif()
  target_compile_options(perm_kernels_${set} PRIVATE ${PERM_WARNINGS} ${march_flags})
  target_sources(perm PRIVATE $<TARGET_OBJECTS:perm_kernels_${set}>)
  list(APPEND PERM_KERNEL_OBJECT_LISTS "$<JOIN:$<TARGET_OBJECTS:perm_kernels_${set}>,|>")
endforeach()
# The kernel objects must define no external symbol outside their own namespaces (else the linker could merge
# an AVX-512 copy of some inline function into the baseline code): checked on every build of the library.
if(NOT MSVC)
  add_custom_command(TARGET perm POST_BUILD
    COMMAND ${CMAKE_COMMAND} "-DNM=${CMAKE_NM}" "-DOBJECTS=$<JOIN:${PERM_KERNEL_OBJECT_LISTS},|>"
            -P ${PROJECT_SOURCE_DIR}/cmake/check_kernel_symbols.cmake
    VERBATIM)
endif()
target_include_directories(perm PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(perm PUBLIC Eigen3::Eigen OpenMP::OpenMP_CXX ${PERM_FFTW_TARGET} ${CMAKE_DL_LIBS}
                                  nlohmann_json::nlohmann_json PNG::PNG ZLIB::ZLIB)
target_compile_options(perm PRIVATE ${PERM_WARNINGS} ${PERM_ARCH_FLAGS})
target_compile_definitions(perm PUBLIC PERM_VERSION="${PROJECT_VERSION}")
if(PERM_NATIVE_ARCH)
  target_compile_definitions(perm PRIVATE PERM_BUILD_NATIVE_ARCH=1)
endif()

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
