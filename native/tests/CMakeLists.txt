# GoogleTest suites (one file per area, all in one executable) and the pytest suite, all run by ctest.
find_package(GTest REQUIRED)
include(GoogleTest)
file(GLOB PERM_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/cpp/*.cpp)
add_executable(perm_tests ${PERM_TEST_SOURCES})
target_link_libraries(perm_tests PRIVATE perm GTest::gtest GTest::gtest_main)
target_include_directories(perm_tests PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/cpp ${PROJECT_SOURCE_DIR}/native/src)
target_compile_definitions(perm_tests PRIVATE PERM_TEST_DATA_DIR="${CMAKE_CURRENT_SOURCE_DIR}/data"
                                              PERM_ASSETS_DIR="${PROJECT_SOURCE_DIR}/assets")
target_compile_options(perm_tests PRIVATE ${PERM_WARNINGS} ${PERM_ARCH_FLAGS})
# Passive OpenMP waits: ctest runs two tests at once on two cores, and spinning barriers of oversubscribed
# threads made small-model tests 10-25x slower (measured on the fit tests).
gtest_discover_tests(perm_tests DISCOVERY_TIMEOUT 60 PROPERTIES ENVIRONMENT "OMP_NUM_THREADS=2;OMP_WAIT_POLICY=PASSIVE")

if(PERM_BUILD_PYTHON)
  # pytest for the Python module, with Debian's interpreter (the one the module is built for).
  add_test(NAME pytest
           COMMAND ${PERM_PYTHON_EXECUTABLE} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/python)
  set_tests_properties(pytest PROPERTIES
    ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE;PYTHONPATH=${PROJECT_BINARY_DIR}/python;PERM_CLI=${PROJECT_BINARY_DIR}/bin/perm;PERM_ASSETS_DIR=${PROJECT_SOURCE_DIR}/assets"
    # pytest exits 5 when it collects no test: that must fail, and it does (non-zero).
    TIMEOUT 1800)
endif()

# The smoke path on older CPUs (qemu-user: Haswell without AVX-512, Nehalem without AVX): the module must pick
# their kernel sets, run, and give the native run's hair.
if(PERM_BUILD_PYTHON AND PERM_X86_64)
  add_test(NAME portable_qemu
           COMMAND ${PERM_PYTHON_EXECUTABLE} -m pytest -q -p no:cacheprovider ${CMAKE_CURRENT_SOURCE_DIR}/portable)
  set_tests_properties(portable_qemu PROPERTIES
    ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE;PYTHONPATH=${PROJECT_BINARY_DIR}/python;PERM_ASSETS_DIR=${PROJECT_SOURCE_DIR}/assets;PERM_CLI=${PROJECT_BINARY_DIR}/bin/perm"
    TIMEOUT 1800)
endif()

# The add-on's bpy-free core (addon/perm_hair/core) in plain Python, outside Blender.
if(PERM_BUILD_PYTHON)
  add_test(NAME addon_core_pytest
           COMMAND ${PERM_PYTHON_EXECUTABLE} -m pytest -q -p no:cacheprovider ${PROJECT_SOURCE_DIR}/addon/tests)
  set_tests_properties(addon_core_pytest PROPERTIES
    ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE;PERM_PYTHONPATH=${PROJECT_BINARY_DIR}/python;PERM_ASSETS_DIR=${PROJECT_SOURCE_DIR}/assets"
    TIMEOUT 600)
endif()

# Tests inside headless Blender (blender_tests/, pytest in Blender's Python), when Blender is installed.
find_program(PERM_BLENDER blender)
if(PERM_BLENDER AND PERM_BUILD_PYTHON)
  add_test(NAME blender_tests
           COMMAND ${PERM_BLENDER} -b --factory-startup --python-exit-code 1
                   -P ${PROJECT_SOURCE_DIR}/blender_tests/run.py --)
  set_tests_properties(blender_tests PROPERTIES
    ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE;PERM_PYTHONPATH=${PROJECT_BINARY_DIR}/python;PERM_ASSETS_DIR=${PROJECT_SOURCE_DIR}/assets"
    TIMEOUT 900 LABELS blender)
  # Undo in a real window (a virtual X display): Ctrl-Z after a slider, Add Perm Hair, Transfer Curls, a fit.
  find_program(PERM_XVFB_RUN xvfb-run)
  if(PERM_XVFB_RUN)
    add_test(NAME blender_window_undo
             COMMAND ${PERM_XVFB_RUN} -a -s "-screen 0 1280x1024x24" ${PERM_BLENDER} --factory-startup
                     -P ${PROJECT_SOURCE_DIR}/blender_tests/window/undo_in_a_window.py)
    set_tests_properties(blender_window_undo PROPERTIES
      ENVIRONMENT "OMP_WAIT_POLICY=PASSIVE;PERM_PYTHONPATH=${PROJECT_BINARY_DIR}/python;PERM_ASSETS_DIR=${PROJECT_SOURCE_DIR}/assets"
      TIMEOUT 600 LABELS blender)
  else()
    message(WARNING "xvfb-run not found (install_deps.sh --tests installs it): the windowed undo test is not registered")
  endif()
else()
  message(WARNING "blender not found: the headless-Blender tests are not registered")
endif()

# The same headless-Blender suite in Blender 4.3 (Debian 13 chroot made by native/scripts/install_blender43.sh,
# which test.sh runs first; the script rebuilds the module for the chroot's Python 3.13 and runs the suite).
set(PERM_TRIXIE_ROOT /srv/perm-trixie CACHE PATH "Debian 13 chroot with Blender 4.3 (install_blender43.sh)")
if(PERM_BUILD_PYTHON AND EXISTS ${PERM_TRIXIE_ROOT}/usr/bin/blender)
  add_test(NAME blender43_tests
           COMMAND bash ${PROJECT_SOURCE_DIR}/native/scripts/install_blender43.sh --test)
  set_tests_properties(blender43_tests PROPERTIES
    ENVIRONMENT "PERM_TRIXIE_ROOT=${PERM_TRIXIE_ROOT}" TIMEOUT 1800 LABELS blender RUN_SERIAL TRUE)
endif()
