// Placeholder until the scalp area lands its sub-commands.
#include "commands.h"
namespace perm::cli {
void register_scalp_commands(CLI::App&) {}
}  // namespace perm::cli
