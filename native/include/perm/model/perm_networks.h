// The networks inside a PermModel, for the code that trains, evaluates or converts them (perm/train, the
// converter's tests). Everyone else uses PermModel's own calls; reaching in through here invalidates nothing,
// so call PermModel::invalidate() after changing weights.
#pragma once

#include "perm/model/encoder.h"
#include "perm/model/perm.h"
#include "perm/model/stylegan.h"
#include "perm/model/unet.h"

namespace perm::model {

struct PermNetworks {
  static GuideGenerator& guide(PermModel& m) { return *m.guide_; }         // G
  static Upsampler& superres(PermModel& m) { return *m.superres_; }         // F
  static ResidualDecoder& residual(PermModel& m) { return *m.residual_; }   // D
  static Encoder& encoder(PermModel& m) { return *m.encoder_; }             // E
};

}  // namespace perm::model
