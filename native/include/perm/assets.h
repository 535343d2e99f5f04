// Where the assets are (our head, the shipped codec and model): no path of the build machine is compiled in.
#pragma once

#include <string>

namespace perm {

// $PERM_ASSETS_DIR when set, else the nearest `assets` folder holding head/head.obj found walking up from the
// running program's own file (the CLI in build/bin, the Python module in build/python/perm, an installed copy
// beside its assets), else "assets" (relative to the working directory).
std::string assets_dir();
std::string default_head_dir();    // assets_dir() + "/head"
std::string default_codec_path();  // assets_dir() + "/models/codec.safetensors"

}  // namespace perm
