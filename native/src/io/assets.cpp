// assets_dir() (perm/assets.h): the environment, else a walk up from this library's own file.
#include "perm/assets.h"

#include <cstdlib>
#include <filesystem>
#include <system_error>

#if defined(__unix__) || defined(__APPLE__)
#include <dlfcn.h>
#endif

namespace fs = std::filesystem;

namespace perm {

namespace {
// The file holding this code: the executable it is linked into, or the Python module.
fs::path own_file() {
#if defined(__unix__) || defined(__APPLE__)
  Dl_info info{};
  if (dladdr(reinterpret_cast<void*>(&own_file), &info) && info.dli_fname) {
    std::error_code ec;
    fs::path p = fs::canonical(info.dli_fname, ec);
    if (!ec) return p;
  }
#endif
  return {};
}
}  // namespace

std::string assets_dir() {
  if (const char* env = std::getenv("PERM_ASSETS_DIR"); env && *env) return env;
  std::error_code ec;
  fs::path dir = own_file().parent_path();
  for (int up = 0; up < 6 && !dir.empty(); ++up, dir = dir.parent_path()) {
    if (fs::is_regular_file(dir / "assets" / "head" / "head.obj", ec)) return (dir / "assets").string();
    if (dir == dir.parent_path()) break;
  }
  return "assets";
}

std::string default_head_dir() { return assets_dir() + "/head"; }
std::string default_codec_path() { return assets_dir() + "/models/codec.safetensors"; }

}  // namespace perm
