// Network weights through safetensors files: exact round trip, and every mismatch named before anything
// is written.
#include <gtest/gtest.h>

#include <cmath>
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

// binary16: exact for representable values (every one of the 65536 bit patterns round-trips), nearest-even
// rounding in between, overflow to inf, subnormals, NaN kept.
TEST(ModelWeights, HalfFloatConversionIsIeee) {
  for (uint32_t h = 0; h < 65536; ++h) {
    const float f = half_to_float(uint16_t(h));
    if (std::isnan(f)) {
      EXPECT_TRUE(std::isnan(half_to_float(float_to_half(f)))) << h;
      continue;
    }
    ASSERT_EQ(float_to_half(f), uint16_t(h)) << "bit pattern " << h << " value " << f;
  }
  EXPECT_EQ(half_to_float(0x3c00), 1.f);
  EXPECT_EQ(half_to_float(0x7bff), 65504.f);
  EXPECT_EQ(half_to_float(0x0001), std::ldexp(1.f, -24));
  EXPECT_EQ(float_to_half(1.f + std::ldexp(1.f, -11)), 0x3c00);        // halfway: to even (down)
  EXPECT_EQ(float_to_half(1.f + 3 * std::ldexp(1.f, -11)), 0x3c02);    // halfway: to even (up)
  EXPECT_EQ(float_to_half(1.f + std::ldexp(1.3f, -11)), 0x3c01);       // above halfway: up
  EXPECT_EQ(float_to_half(65520.f), 0x7c00);                            // rounds past the largest: inf
  EXPECT_EQ(float_to_half(-1e9f), 0xfc00);
  EXPECT_EQ(float_to_half(std::ldexp(1.f, -26)), 0x0000);               // below half the smallest subnormal
  EXPECT_EQ(float_to_half(std::ldexp(3.f, -26)), 0x0001);
  // Relative error of a normal value is at most 2^-11.
  nn::Rng r(5);
  for (int i = 0; i < 10000; ++i) {
    const float x = float(r.normal()) * 3.f;
    if (std::abs(x) < 1e-4f) continue;
    EXPECT_LE(std::abs(half_to_float(float_to_half(x)) - x), std::ldexp(std::abs(x), -11) * 1.0001f) << x;
  }
}

TEST(ModelWeights, F16ParametersLoadWidenedAndBuffersStayExact) {
  GuideGenerator a(small_config()), b(small_config());
  nn::Rng ra(1), rb(2);
  a.init(ra);
  b.init(rb);
  a.mapping.w_avg.fill(0.1f);  // not representable in F16: must stay exact as a buffer
  TensorFile f;
  add_weights(f, a.parameters(), a.buffers(), "G.", DType::F16);
  for (const auto& p : a.parameters()) EXPECT_EQ(f.tensors.at("G." + p.name).dtype, DType::F16) << p.name;
  for (const auto& q : a.buffers()) EXPECT_EQ(f.tensors.at("G." + q.name).dtype, DType::F32) << q.name;
  load_weights(round_trip(f), b.parameters(), b.buffers(), "G.");
  EXPECT_EQ(b.mapping.w_avg[0], 0.1f);
  const auto pa = a.parameters(), pb = b.parameters();
  for (size_t i = 0; i < pa.size(); ++i)
    for (int64_t k = 0; k < pa[i].param->value.numel(); ++k)
      ASSERT_EQ(pb[i].param->value[k], half_to_float(float_to_half(pa[i].param->value[k]))) << pa[i].name;
  TensorFile bad;
  EXPECT_THROW(add_weights(bad, a.parameters(), a.buffers(), "", DType::BF16), std::invalid_argument);
}
