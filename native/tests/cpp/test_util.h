// Helpers shared by the GoogleTest suites.
#pragma once

#include <gtest/gtest.h>

#include <exception>
#include <string>

namespace perm_test {

// The message of the exception `f` throws; a test that expected one and got none fails here.
template <typename F>
std::string error_of(F&& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  ADD_FAILURE() << "expected an exception, none was thrown";
  return "<no exception>";
}

}  // namespace perm_test
