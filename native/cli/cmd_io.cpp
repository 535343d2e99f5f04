// Placeholder until the io area lands its sub-commands.
#include "commands.h"
namespace perm::cli {
void register_io_commands(CLI::App&) {}
}  // namespace perm::cli
