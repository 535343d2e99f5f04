# The Python module: C++ extension `perm._perm` plus the thin package in perm/, assembled in
# ${PROJECT_BINARY_DIR}/python so that PYTHONPATH=<build>/python makes `import perm` work.
set(PYTHON_EXECUTABLE ${PERM_PYTHON_EXECUTABLE})
set(PYBIND11_FINDPYTHON OFF)
find_package(pybind11 CONFIG REQUIRED)
file(GLOB PERM_PY_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/*.cpp)
pybind11_add_module(_perm ${PERM_PY_SOURCES})
target_link_libraries(_perm PRIVATE perm)
target_compile_options(_perm PRIVATE ${PERM_WARNINGS} ${PERM_ARCH_FLAGS})
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  # pybind11 links with plain -flto, whose LTRANS then runs serially with a warning: use the jobserver.
  target_link_options(_perm PRIVATE -flto=auto)
endif()
set(PERM_PY_OUT ${PROJECT_BINARY_DIR}/python/perm)
set_target_properties(_perm PROPERTIES LIBRARY_OUTPUT_DIRECTORY ${PERM_PY_OUT})
file(GLOB PERM_PY_FILES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/perm/*.py)
add_custom_target(perm_python_package ALL
  COMMAND ${CMAKE_COMMAND} -E make_directory ${PERM_PY_OUT}
  COMMAND ${CMAKE_COMMAND} -E copy_if_different ${PERM_PY_FILES} ${PERM_PY_OUT}
  DEPENDS ${PERM_PY_FILES})
add_dependencies(_perm perm_python_package)

# The docstrings (src/docstrings.inl, committed) are generated from the headers' doc comments by
# tools/gen_docstrings.py. The build only checks that the copy is current, and fails naming the command that
# regenerates it: a header comment edited without it never reaches the module unnoticed.
file(GLOB_RECURSE PERM_DOC_HEADERS CONFIGURE_DEPENDS ${PROJECT_SOURCE_DIR}/native/include/perm/*.h)
add_custom_command(OUTPUT ${CMAKE_CURRENT_BINARY_DIR}/docstrings.checked
  COMMAND ${PERM_PYTHON_EXECUTABLE} ${CMAKE_CURRENT_SOURCE_DIR}/tools/gen_docstrings.py --check
  COMMAND ${CMAKE_COMMAND} -E touch ${CMAKE_CURRENT_BINARY_DIR}/docstrings.checked
  DEPENDS ${PERM_DOC_HEADERS} ${PERM_PY_SOURCES} ${CMAKE_CURRENT_SOURCE_DIR}/src/docstrings.inl
          ${CMAKE_CURRENT_SOURCE_DIR}/tools/gen_docstrings.py
  COMMENT "Checking native/python/src/docstrings.inl against the headers' doc comments"
  VERBATIM)
add_custom_target(perm_docstrings DEPENDS ${CMAKE_CURRENT_BINARY_DIR}/docstrings.checked)
add_dependencies(_perm perm_docstrings)
