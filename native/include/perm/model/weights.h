// Network weights <-> safetensors tensors: every named parameter and buffer of a network (dotted names
// as in the official state dicts) as an F32 tensor of its shape. Loading validates everything against the
// network as configured and names the first mismatch, so a file for another configuration never loads
// half-way.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "perm/nn/module.h"
#include "perm/safetensors.h"

namespace perm::model {

// Adds prefix+name -> tensor for every parameter (as `param_dtype`: F32, or F16 to halve a shipped model's
// size), then every buffer (always F32: running averages and statistics keep full precision). Throws
// std::invalid_argument on a duplicate name (two networks written under the same prefix) or another dtype.
void add_weights(TensorFile& file, const std::vector<nn::NamedParameter>& params,
                 const std::vector<nn::NamedBuffer>& buffers, const std::string& prefix = "",
                 DType param_dtype = DType::F32);

// IEEE 754 binary16 <-> binary32. float_to_half rounds to nearest even; overflow gives ±inf, NaN stays NaN.
uint16_t float_to_half(float f);
float half_to_float(uint16_t h);

// Copies prefix+name of the file into every parameter and buffer. Each must be present, F32 or F16 (widened
// on load), with the network's exact shape. With `strict`, a tensor under `prefix` that the network does not have is an error
// too. Nothing is written unless everything checks out. Errors name the file (file.source) and the tensor.
void load_weights(const TensorFile& file, const std::vector<nn::NamedParameter>& params,
                  const std::vector<nn::NamedBuffer>& buffers, const std::string& prefix = "", bool strict = true);

}  // namespace perm::model
