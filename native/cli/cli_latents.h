// Shared by the CLI commands that write θ, β (W+) as JSON (generate, fit3d, fit-image --model).
#pragma once

#include <fstream>
#include <nlohmann/json.hpp>
#include <stdexcept>
#include <string>
#include <vector>

#include "perm/file.h"
#include "perm/model/perm.h"

namespace perm::cli {

// `extra` (model name, seeds, errors...) plus theta, beta with their shapes and the frame, written to path.
inline void write_latents_json(const std::string& path, const model::PermModel& m, const nn::Tensor& theta,
                               const nn::Tensor& beta, nlohmann::json extra) {
  extra["config"] = m.config().name;
  extra["theta"] = std::vector<float>(theta.begin(), theta.end());
  extra["theta_shape"] = {m.config().theta_ws(), m.config().guide.w_dim};
  extra["beta"] = std::vector<float>(beta.begin(), beta.end());
  extra["beta_shape"] = {m.config().beta_ws(), m.config().residual.w_dim};
  extra["frame"] = "blender";
  write_file_atomic(path, extra.dump() + "\n");
}

}  // namespace perm::cli
