// Network weights through safetensors files: exact round trip, and every mismatch named before anything
// is written.
#include <gtest/gtest.h>

#include <cstring>

#include "perm/model/stylegan.h"
#include "perm/model/weights.h"
#include "perm/nn/tensor.h"

using namespace perm;
using namespace perm::model;

namespace {

StyleGanConfig small_config(int res = 8) {
  StyleGanConfig c;
  c.z_dim = 4, c.w_dim = 5, c.mapping_layers = 2, c.img_resolution = res, c.img_channels = 3;
  c.channel_base = 64, c.channel_max = 6, c.decoder_hidden = 6;
  return c;
}

TensorFile round_trip(const TensorFile& f) {
  const std::vector<uint8_t> bytes = serialize_safetensors(f);
  return parse_safetensors(bytes.data(), bytes.size(), "weights.safetensors");
}

}  // namespace

TEST(ModelWeights, RoundTripGivesTheSameNetworkBitForBit) {
  GuideGenerator a(small_config()), b(small_config());
  nn::Rng ra(1), rb(2);
  a.init(ra);
  b.init(rb);
  a.mapping.w_avg.fill(0.25f);  // a buffer, not a parameter: must travel too
  TensorFile f;
  add_weights(f, a.parameters(), a.buffers(), "G.");
  load_weights(round_trip(f), b.parameters(), b.buffers(), "G.");
  nn::Rng rz(3);
  nn::Tensor z({2, 4});
  rz.fill_normal(z);
  const TextureOutput oa = a.synthesize(a.map(z, 0.7f)), ob = b.synthesize(b.map(z, 0.7f));
  ASSERT_EQ(oa.image.numel(), ob.image.numel());
  EXPECT_EQ(std::memcmp(oa.image.data(), ob.image.data(), sizeof(float) * oa.image.numel()), 0);
  EXPECT_EQ(std::memcmp(oa.mask.data(), ob.mask.data(), sizeof(float) * oa.mask.numel()), 0);
}

TEST(ModelWeights, MismatchesAreNamedAndNothingIsWritten) {
  GuideGenerator a(small_config(8)), other(small_config(16));
  nn::Rng r(1);
  a.init(r);
  TensorFile f;
  add_weights(f, other.parameters(), other.buffers());  // a file for another configuration
  const std::vector<nn::NamedParameter> params = a.parameters();
  const std::vector<float> before(params[0].param->value.data(), params[0].param->value.end());
  try {
    load_weights(round_trip(f), params, a.buffers());
    FAIL() << "a 16x16 file loaded into an 8x8 network";
  } catch (const std::invalid_argument& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("weights.safetensors"), std::string::npos) << msg;
    EXPECT_NE(msg.find("unexpected tensor"), std::string::npos) << msg;  // b16 layers the 8x8 net lacks
  }
  EXPECT_EQ(std::vector<float>(params[0].param->value.data(), params[0].param->value.end()), before);

  TensorFile g;
  add_weights(g, a.parameters(), a.buffers());
  TensorFile missing = g;
  missing.tensors.erase(params[3].name);
  EXPECT_THROW(
      {
        try {
          load_weights(missing, a.parameters(), a.buffers());
        } catch (const std::invalid_argument& e) {
          EXPECT_NE(std::string(e.what()).find("missing tensor '" + params[3].name + "'"), std::string::npos);
          throw;
        }
      },
      std::invalid_argument);
  TensorFile wrong_dtype = g;
  wrong_dtype.tensors[params[0].name].dtype = DType::I32;
  EXPECT_THROW(load_weights(wrong_dtype, a.parameters(), a.buffers()), std::invalid_argument);
  TensorFile wrong_shape = g;
  wrong_shape.tensors[params[0].name].shape.push_back(1);
  EXPECT_THROW(load_weights(wrong_shape, a.parameters(), a.buffers()), std::invalid_argument);
  // Not strict: extra tensors (another network in the same file) are fine.
  TensorFile extra = g;
  extra.tensors["other.weight"] = extra.tensors[params[0].name];
  EXPECT_THROW(load_weights(extra, a.parameters(), a.buffers(), "", true), std::invalid_argument);
  EXPECT_NO_THROW(load_weights(extra, a.parameters(), a.buffers(), "", false));
  TensorFile twice;
  add_weights(twice, a.parameters(), a.buffers(), "G.");
  EXPECT_THROW(add_weights(twice, a.parameters(), a.buffers(), "G."), std::invalid_argument);
}
