// libFuzzer target: the PNG decoder (perm::decode_png, libpng).
#include "fuzz_common.h"
#include "perm/image.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  perm::Image im;
  try {
    im = perm::decode_png(data, size, "fuzz.png");
  } catch (const std::runtime_error&) {
    return 0;
  } catch (const std::invalid_argument&) {
    return 0;
  }
  perm_fuzz::check(im.channels >= 1 && im.channels <= 4, "1..4 channels");
  perm_fuzz::check(im.pixels.size() == size_t(im.width) * size_t(im.height) * size_t(im.channels), "pixel count");
  return 0;
}
