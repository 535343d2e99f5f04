// perm: command-line front end of the Perm Hair library. Errors print one line and exit 1.
#include <cctype>
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>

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

// An error message for the terminal: valid UTF-8 (a path or a style name in any script) kept, every other byte
// (a parser quoting part of a multi-byte sequence, or binary from a file) as \xNN, so one bad byte cannot turn the
// rest of the line into mojibake or reach a log that expects text.
std::string printable_utf8(const char* what) {
  static const char* hex = "0123456789abcdef";
  std::string out;
  const auto* s = reinterpret_cast<const unsigned char*>(what);
  for (size_t i = 0; s[i];) {
    const unsigned char c = s[i];
    size_t n = c < 0x80 ? 1 : (c >> 5) == 6 ? 2 : (c >> 4) == 14 ? 3 : (c >> 3) == 30 ? 4 : 0;
    for (size_t k = 1; k < n; ++k)
      if ((s[i + k] >> 6) != 2) n = 0;  // a NUL ends the check too: it is not a continuation byte
    if (n == 2 && c < 0xc2) n = 0;  // overlong
    if (n == 1 && (c < 0x20 && c != '\t')) n = 0;  // control characters
    if (n == 0) {
      out += "\\x";
      out += hex[c >> 4];
      out += hex[c & 15];
      ++i;
    } else {
      out.append(reinterpret_cast<const char*>(s + i), n);
      i += n;
    }
  }
  return out;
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
    std::fprintf(stderr, "perm: error: %s\n", printable_utf8(e.what()).c_str());
    return 1;
  }
  return 0;
}
