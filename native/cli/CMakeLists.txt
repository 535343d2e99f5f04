# The `perm` command-line tool. Each area adds its sub-commands in its own cmd_<area>.cpp.
find_package(CLI11 REQUIRED)
file(GLOB PERM_CLI_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*.cpp)
add_executable(perm_cli ${PERM_CLI_SOURCES})
set_target_properties(perm_cli PROPERTIES OUTPUT_NAME perm RUNTIME_OUTPUT_DIRECTORY ${PROJECT_BINARY_DIR}/bin)
target_link_libraries(perm_cli PRIVATE perm CLI11::CLI11)
target_compile_options(perm_cli PRIVATE ${PERM_WARNINGS} ${PERM_ARCH_FLAGS})
