// Placeholder until the codec area lands its sub-commands.
#include "commands.h"
namespace perm::cli {
void register_codec_commands(CLI::App&) {}
}  // namespace perm::cli
