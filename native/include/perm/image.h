// Images: 8-bit PNG (grey, grey+alpha, RGB, RGBA) read and written through libpng.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace perm {

struct Image {
  int width = 0, height = 0, channels = 0;  // channels 1..4
  std::vector<uint8_t> pixels;               // row-major, top row first, interleaved channels
};

// Errors name the file and what is wrong (not a PNG, truncated, unsupported bit depth...).
Image read_png(const std::string& path);
Image decode_png(const uint8_t* data, size_t size, const std::string& name = "<memory>");
void write_png(const std::string& path, const Image& image);

}  // namespace perm
