// perm: command-line front end of the Perm Hair library. Errors print one line and exit 1.
#include <cctype>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <exception>

#include "commands.h"
#include "perm/system.h"

namespace {
// CLI11 reads "-1" into an unsigned option as 2^64 - 1, and a number past 2^64 saturates to it: every unsigned
// option of every command refuses both instead, naming the option.
void refuse_negative_unsigned(CLI::App* app) {
  static const CLI::Validator kUnsigned(
      [](std::string& s) -> std::string {
        size_t i = 0;
        while (i < s.size() && std::isspace(static_cast<unsigned char>(s[i]))) ++i;
        if (i == s.size() || !std::isdigit(static_cast<unsigned char>(s[i])))
          return "'" + s + "' is not a non-negative integer";
        errno = 0;
        (void)std::strtoull(s.c_str(), nullptr, 10);  // only the range is checked here; CLI11 converts
        if (errno == ERANGE) return "'" + s + "' is larger than 2^64 - 1";
        return std::string();
      },
      "UINT");
  for (CLI::Option* o : app->get_options()) {
    if (o->get_type_name().rfind("UINT", 0) == 0) o->check(kUnsigned);
  }
  for (CLI::App* sub : app->get_subcommands({})) refuse_negative_unsigned(sub);
}
}  // namespace

int main(int argc, char** argv) {
  // Passive OpenMP waits unless the user chose (starts the program again when it sets them; perm/system.h).
  perm::exec_with_omp_defaults(argv);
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
  refuse_negative_unsigned(&app);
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
