// perm: command-line front end of the Perm Hair library. Errors print one line and exit 1.
#include <cstdio>
#include <exception>

#include "commands.h"

int main(int argc, char** argv) {
  CLI::App app{"perm: parametric 3D hair (Perm, He et al. ICLR 2025) on the CPU", "perm"};
  app.require_subcommand(1);
  app.set_version_flag("--version", std::string("perm ") + PERM_VERSION);
  perm::cli::register_io_commands(app);
  perm::cli::register_codec_commands(app);
  perm::cli::register_scalp_commands(app);
  perm::cli::register_groom_commands(app);
  perm::cli::register_fit_commands(app);
  perm::cli::register_train_commands(app);
  perm::cli::register_train_net_commands(app);
  perm::cli::register_model_commands(app);
  perm::cli::register_eval_commands(app);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "perm: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
