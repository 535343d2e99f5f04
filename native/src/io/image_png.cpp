// PNG images (perm/image.h) through libpng's classic API.
//
// libpng reports errors by longjmp. No C++ object with a destructor lives in the frames that longjmp
// crosses: the decoder/encoder bodies keep only plain locals, write into buffers owned by the caller, and
// return an error message that the C++ wrapper turns into an exception naming the file.
#include <png.h>

#include <csetjmp>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <stdexcept>

#include "perm/file.h"
#include "perm/image.h"

namespace perm {
namespace {

constexpr png_uint_32 kMaxSide = 1u << 15;          // 32768 px per side
constexpr size_t kMaxPixels = 40000000;             // 40 Mpx in all (an 8K photo is 33): past it, fits and
                                                     // renders at that size run out of memory

struct PngContext {
  const uint8_t* data = nullptr;  // input bytes (decode)
  size_t size = 0, pos = 0;
  std::vector<uint8_t>* out = nullptr;  // output bytes (encode)
  char error[256] = {0};
};

void on_error(png_structp png, png_const_charp msg) {
  auto* ctx = static_cast<PngContext*>(png_get_error_ptr(png));
  std::snprintf(ctx->error, sizeof ctx->error, "%s", msg ? msg : "libpng error");
  png_longjmp(png, 1);
}
void on_warning(png_structp, png_const_charp) {}
void on_write(png_structp png, png_bytep data, png_size_t length) {
  auto* ctx = static_cast<PngContext*>(png_get_io_ptr(png));
  ctx->out->insert(ctx->out->end(), data, data + length);
}
void on_flush(png_structp) {}

void on_read(png_structp png, png_bytep out, png_size_t n) {
  auto* ctx = static_cast<PngContext*>(png_get_io_ptr(png));
  if (n > ctx->size - ctx->pos) png_error(png, "truncated file");
  std::memcpy(out, ctx->data + ctx->pos, n);
  ctx->pos += n;
}

// Returns false with ctx->error set on failure. Plain locals only.
bool decode_into(PngContext* ctx, Image* image, std::vector<png_bytep>* row_ptrs) {
  png_structp png = png_create_read_struct(PNG_LIBPNG_VER_STRING, ctx, on_error, on_warning);
  if (!png) {
    std::snprintf(ctx->error, sizeof ctx->error, "out of memory");
    return false;
  }
  png_infop info = png_create_info_struct(png);
  if (!info) {
    png_destroy_read_struct(&png, nullptr, nullptr);
    std::snprintf(ctx->error, sizeof ctx->error, "out of memory");
    return false;
  }
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_read_struct(&png, &info, nullptr);
    return false;
  }
  png_set_user_limits(png, kMaxSide, kMaxSide);
  png_set_chunk_malloc_max(png, 64u << 20);
  png_set_read_fn(png, ctx, on_read);
  png_read_info(png, info);
  const png_uint_32 w = png_get_image_width(png, info), h = png_get_image_height(png, info);
  const int color = png_get_color_type(png, info), depth = png_get_bit_depth(png, info);
  if (size_t(w) * size_t(h) > kMaxPixels) {
    std::snprintf(ctx->error, sizeof ctx->error, "%ux%u pixels: more than the 40 Mpx this reader takes (scale it down)",
                  unsigned(w), unsigned(h));
    png_longjmp(png, 1);
  }
  // Normalise to 8-bit grey / grey+alpha / RGB / RGBA.
  if (color == PNG_COLOR_TYPE_PALETTE) png_set_palette_to_rgb(png);
  if (color == PNG_COLOR_TYPE_GRAY && depth < 8) png_set_expand_gray_1_2_4_to_8(png);
  if (png_get_valid(png, info, PNG_INFO_tRNS)) png_set_tRNS_to_alpha(png);
  if (depth == 16) png_set_strip_16(png);
  png_set_interlace_handling(png);
  png_read_update_info(png, info);
  const int channels = png_get_channels(png, info);
  if (channels < 1 || channels > 4 || png_get_rowbytes(png, info) != size_t(w) * size_t(channels))
    png_error(png, "unsupported pixel layout after conversion");
  image->width = int(w);
  image->height = int(h);
  image->channels = channels;
  // Sizes are bounded above (kMaxPixels), and these run in our own frame, never inside a libpng callback.
  image->pixels.resize(size_t(w) * h * channels);
  row_ptrs->resize(h);
  for (png_uint_32 y = 0; y < h; ++y) (*row_ptrs)[y] = image->pixels.data() + size_t(y) * w * channels;
  png_read_image(png, row_ptrs->data());
  png_read_end(png, nullptr);
  png_destroy_read_struct(&png, &info, nullptr);
  return true;
}

bool encode_into(PngContext* ctx, const Image* image, std::vector<png_bytep>* row_ptrs) {
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, ctx, on_error, on_warning);
  if (!png) {
    std::snprintf(ctx->error, sizeof ctx->error, "out of memory");
    return false;
  }
  png_infop info = png_create_info_struct(png);
  if (!info) {
    png_destroy_write_struct(&png, nullptr);
    std::snprintf(ctx->error, sizeof ctx->error, "out of memory");
    return false;
  }
  if (setjmp(png_jmpbuf(png))) {
    png_destroy_write_struct(&png, &info);
    return false;
  }
  static const int kColor[5] = {0, PNG_COLOR_TYPE_GRAY, PNG_COLOR_TYPE_GRAY_ALPHA, PNG_COLOR_TYPE_RGB,
                                PNG_COLOR_TYPE_RGB_ALPHA};
  png_set_write_fn(png, ctx, on_write, on_flush);
  png_set_IHDR(png, info, png_uint_32(image->width), png_uint_32(image->height), 8, kColor[image->channels],
               PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT, PNG_FILTER_TYPE_DEFAULT);
  png_write_info(png, info);
  png_write_image(png, row_ptrs->data());
  png_write_end(png, nullptr);
  png_destroy_write_struct(&png, &info);
  return true;
}

}  // namespace

Image decode_png(const uint8_t* data, size_t size, const std::string& name) {
  if (!data || size < 8 || png_sig_cmp(data, 0, 8) != 0)
    throw std::runtime_error(name + ": not a PNG file (bad signature)");
  PngContext ctx;
  ctx.data = data;
  ctx.size = size;
  Image image;
  std::vector<png_bytep> rows;
  if (!decode_into(&ctx, &image, &rows)) throw std::runtime_error(name + ": invalid PNG: " + ctx.error);
  return image;
}

Image read_png(const std::string& path) {
  const std::string bytes = read_file(path, size_t(512) << 20, "PNG file");
  return decode_png(reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size(), path);
}

void write_png(const std::string& path, const Image& image) {
  if (image.channels < 1 || image.channels > 4)
    throw std::invalid_argument(path + ": image channels " + std::to_string(image.channels) + ", expected 1..4");
  if (image.width <= 0 || image.height <= 0 || png_uint_32(image.width) > kMaxSide ||
      png_uint_32(image.height) > kMaxSide)
    throw std::invalid_argument(path + ": image size " + std::to_string(image.width) + "x" +
                                std::to_string(image.height) + ", expected 1..32768 per side");
  const size_t row = size_t(image.width) * image.channels;
  if (image.pixels.size() != row * image.height)
    throw std::invalid_argument(path + ": image pixels has " + std::to_string(image.pixels.size()) +
                                " bytes, expected width*height*channels = " + std::to_string(row * image.height));
  std::vector<png_bytep> rows(image.height);
  for (int y = 0; y < image.height; ++y) rows[y] = const_cast<png_bytep>(image.pixels.data() + y * row);
  std::vector<uint8_t> bytes;
  PngContext ctx;
  ctx.out = &bytes;
  if (!encode_into(&ctx, &image, &rows)) throw std::runtime_error(path + ": PNG encoding failed: " + ctx.error);
  write_file_atomic(path, bytes.data(), bytes.size());  // encoded in memory: a failure never truncates the file
}

}  // namespace perm
