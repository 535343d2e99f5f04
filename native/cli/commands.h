// Sub-command registration for the `perm` CLI: one function per area, defined in cmd_<area>.cpp.
#pragma once

#include <CLI/CLI.hpp>

namespace perm::cli {

void register_io_commands(CLI::App& app);     // info, convert
void register_codec_commands(CLI::App& app);  // codec fit | eval | info
void register_scalp_commands(CLI::App& app);  // head, roots, scalp-mask
void register_groom_commands(CLI::App& app);  // groom sample | dataset | stats | body
void register_fit_commands(CLI::App& app);    // camera, orientation-map, render-conditions, fit-image
void register_train_commands(CLI::App& app);  // texture fit | mirror | sheet, train codec | pool | hair-folder, eval-codec
void register_train_net_commands(CLI::App& app);  // train superres | vae | guide | all (after register_train_commands)

void register_model_commands(CLI::App& app);  // model info | random, generate
void register_eval_commands(CLI::App& app);   // eval MODEL

}  // namespace perm::cli
