# Fails when a per-instruction-set kernel object (native/src/cpu/kernels_<set>.cpp) defines an external symbol
# outside its own namespaces perm::cpu::<set> and perm_eigen_<set>. Such a symbol (typically an inline function
# or template emitted out of line) could be merged by the linker with the copy another instruction set's object
# defines, so baseline code would run AVX-512 instructions on a CPU without them.
#   cmake -DNM=nm -DOBJECTS="a.o|b.o" -P check_kernel_symbols.cmake
if(NOT NM OR NOT OBJECTS)
  message(FATAL_ERROR "check_kernel_symbols: NM and OBJECTS are required")
endif()
string(REPLACE "|" ";" objects "${OBJECTS}")
foreach(obj IN LISTS objects)
  get_filename_component(name "${obj}" NAME)
  string(REGEX MATCH "kernels_([a-z0-9_]+)\\.cpp" _ "${name}")
  set(set "${CMAKE_MATCH_1}")
  if(NOT set)
    message(FATAL_ERROR "check_kernel_symbols: cannot tell the kernel set of ${obj}")
  endif()
  execute_process(COMMAND "${NM}" -C --defined-only --extern-only "${obj}"
                  OUTPUT_VARIABLE out RESULT_VARIABLE rc ERROR_VARIABLE err)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "check_kernel_symbols: ${NM} failed on ${obj}: ${err}")
  endif()
  string(REPLACE "\n" ";" lines "${out}")
  set(bad "")
  foreach(line IN LISTS lines)
    if(line STREQUAL "")
      continue()
    endif()
    # "<address> <type> <demangled name>"
    string(REGEX REPLACE "^[0-9a-fA-F]* *[A-Za-z] " "" sym "${line}")
    string(FIND "${sym}" "perm::cpu::${set}::" in_ns)
    string(FIND "${sym}" "perm_eigen_${set}::" in_eigen)
    # The C++ runtime's exception personality pointer: data, the same in every object.
    if(sym STREQUAL "DW.ref.__gxx_personality_v0")
      continue()
    endif()
    # A name that mentions the set's namespace anywhere (a template argument, a return type) is that set's own.
    if(in_ns EQUAL -1 AND in_eigen EQUAL -1)
      list(APPEND bad "${sym}")
    endif()
  endforeach()
  if(bad)
    list(JOIN bad "\n  " listed)
    message(FATAL_ERROR "check_kernel_symbols: ${name} defines external symbols outside perm::cpu::${set} and "
                        "perm_eigen_${set} (they could replace the baseline copies):\n  ${listed}")
  endif()
endforeach()
