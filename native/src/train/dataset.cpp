// Training data: seeds, disentanglement pairs, groom textures (on the fly and pooled), hair folders.
#include "perm/train/dataset.h"
#include "perm/file.h"

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <limits>
#include <stdexcept>
#include <string>

#include "perm/codec.h"
#include "perm/hair.h"
#include "perm/safetensors.h"
#include "perm/scalp.h"
#include "perm/train/augment.h"

namespace fs = std::filesystem;

namespace perm::train {

uint64_t training_seed(uint64_t index) {
  if (index >= kHeldOutSeedBase)
    throw std::out_of_range("training_seed: index " + std::to_string(index) + " reaches the held-out seeds (>= " +
                            std::to_string(kHeldOutSeedBase) + ")");
  return index;
}

uint64_t held_out_seed(uint64_t index) {
  if (index > (uint64_t(1) << 63)) throw std::out_of_range("held_out_seed: index too large");
  return kHeldOutSeedBase + index;
}

bool is_held_out_seed(uint64_t seed) { return seed >= kHeldOutSeedBase; }

GroomPair groom_pair(uint64_t seed) {
  GroomPair p;
  p.base = groom::sample_style(seed);
  p.other_curls = groom::with_other_curls(p.base, seed + 7919);
  p.other_haircut = groom::with_other_haircut(p.base, seed + 104729);
  return p;
}

void check_training_codec(const StrandCodec& codec, int min_coeffs, const std::string& what) {
  if (codec.num_coeffs() == 0) throw std::invalid_argument(what + ": the codec is empty");
  if (codec.info().frame != "blender" || codec.info().units != "m")
    throw std::invalid_argument(what + ": codec frame '" + codec.info().frame + "' units '" + codec.info().units +
                                "', expected frame 'blender' in metres (our head's frame; refit it with perm train codec)");
  if (codec.num_coeffs() < min_coeffs)
    throw std::invalid_argument(what + ": codec has " + std::to_string(codec.num_coeffs()) +
                                " coefficients, expected at least " + std::to_string(min_coeffs));
}

std::string codec_id(const StrandCodec& codec) {
  uint64_t h = 1469598103934665603ull;  // FNV-1a over the basis and mean bytes
  auto mix = [&h](const std::vector<float>& v) {
    const auto* b = reinterpret_cast<const unsigned char*>(v.data());
    for (size_t i = 0; i < v.size() * sizeof(float); ++i) h = (h ^ b[i]) * 1099511628211ull;
  };
  mix(codec.mean_shape());
  mix(codec.blend_shapes());
  char buf[17];
  std::snprintf(buf, sizeof buf, "%016llx", static_cast<unsigned long long>(h));
  return buf;
}

GroomTextureSource::GroomTextureSource(const Head& head, const StrandCodec& codec, int resolution, bool held_out)
    : head_(&head), codec_(&codec), held_out_(held_out) {
  check_training_codec(codec, 1, "GroomTextureSource");
  env_ = groom::head_environment(head);
  texels_ = texel_roots(head, resolution);
}

groom::Style GroomTextureSource::style(uint64_t index) const { return groom::sample_style(seed(index)); }

GeometryTexture GroomTextureSource::texture(const groom::Style& style) const {
  return groom::groom_texture(style, env_, texels_, *codec_);
}

GeometryTexture GroomTextureSource::texture(uint64_t index) const { return texture(style(index)); }

namespace {

// A cached texture is reusable if it reads and its metadata matches all of `want`.
bool cached_matches(const std::string& path, const std::map<std::string, std::string>& want, int channels, int res) {
  if (!fs::exists(path)) return false;
  try {
    std::map<std::string, std::string> meta;
    const GeometryTexture t = read_texture(path, &meta);
    if (t.channels != channels || t.height != res || t.width != res) return false;
    for (const auto& [k, v] : want) {
      auto it = meta.find(k);
      if (it == meta.end() || it->second != v) return false;
    }
    return true;
  } catch (const std::exception&) {
    return false;  // unreadable leftovers are rebuilt
  }
}

// The JSON header of a safetensors file, without reading its tensors.
nlohmann::json safetensors_header(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) throw std::runtime_error(path + ": cannot open");
  unsigned char len[8];
  if (!f.read(reinterpret_cast<char*>(len), 8)) throw std::invalid_argument(path + ": truncated (no header length)");
  uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | len[i];
  const uintmax_t size = fs::file_size(path);
  if (n == 0 || n > size - 8 || n > (uint64_t(100) << 20))
    throw std::invalid_argument(path + ": header length " + std::to_string(n) + " does not fit the file");
  std::string text(size_t(n), '\0');
  if (!f.read(text.data(), std::streamsize(n))) throw std::invalid_argument(path + ": truncated header");
  try {
    nlohmann::json j = nlohmann::json::parse(text);
    if (!j.is_object()) throw std::invalid_argument("");
    return j;
  } catch (const std::exception&) {
    throw std::invalid_argument(path + ": header is not a JSON object");
  }
}

std::string lower(std::string s) {
  for (char& c : s) c = char(std::tolower(static_cast<unsigned char>(c)));
  return s;
}

}  // namespace

size_t build_texture_pool(const std::string& dir, const GroomTextureSource& source, uint64_t first, uint64_t count,
                          const ItemCallback& callback) {
  make_writable_dir(dir);
  size_t made = 0;
  for (uint64_t i = 0; i < count; ++i) {
    const uint64_t seed = source.seed(first + i);
    const std::string path = (fs::path(dir) / ("texture_" + std::to_string(seed) + ".safetensors")).string();
    const groom::Style style = source.style(first + i);
    std::map<std::string, std::string> want{{"seed", std::to_string(seed)},
                                            {"resolution", std::to_string(source.resolution())},
                                            {"codec_id", codec_id(source.codec())},
                                            {"groom_engine", std::to_string(groom::kEngineVersion)}};
    if (!cached_matches(path, want, source.codec().num_coeffs(), source.resolution())) {
      const GeometryTexture t = source.texture(style);
      write_texture(path, t,
                    {{"seed", want["seed"]},
                     {"resolution", want["resolution"]},
                     {"codec_id", want["codec_id"]},
                     {"groom_engine", want["groom_engine"]},
                     {"held_out", is_held_out_seed(seed) ? "1" : "0"},
                     {"style", groom::to_json(style)},
                     {"frame", "blender"},
                     {"units", "m"}});
      ++made;
    }
    if (callback) callback(size_t(i + 1), size_t(count), path);
  }
  return made;
}

std::vector<std::string> list_texture_files(const std::string& dir) {
  if (!fs::is_directory(dir)) throw std::invalid_argument(dir + ": not a directory (expected a folder of textures)");
  std::vector<std::string> out;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.is_regular_file() && lower(e.path().extension().string()) == ".safetensors") out.push_back(e.path().string());
  std::sort(out.begin(), out.end());
  if (out.empty()) throw std::invalid_argument(dir + ": holds no .safetensors texture");
  return out;
}

TextureDataset::TextureDataset(const std::string& dir, const StrandCodec& codec, const ScalpBounds& bounds,
                               int resolution)
    : files_(list_texture_files(dir)), codec_(&codec), bounds_(bounds), resolution_(resolution) {
  check_training_codec(codec, 1, "TextureDataset");
  const std::string id = codec_id(codec);
  for (const std::string& f : files_) {  // headers only (the tensors are read on demand)
    const nlohmann::json h = safetensors_header(f);
    const auto& meta = h.contains("__metadata__") ? h["__metadata__"] : nlohmann::json::object();
    if (!meta.is_object() || meta.value("format", "") != "perm-texture")
      throw std::invalid_argument(f + ": not a Perm geometry texture (metadata 'format')");
    if (!h.contains("texture") || !h["texture"].is_object() || !h["texture"].contains("shape") ||
        !h["texture"]["shape"].is_array() || h["texture"]["shape"].size() != 3)
      throw std::invalid_argument(f + ": missing tensor 'texture' [C, H, W]");
    const auto& shape = h["texture"]["shape"];
    if (!shape[0].is_number_integer() || shape[1] != resolution || shape[2] != resolution)
      throw std::invalid_argument(f + ": texture must be [C, " + std::to_string(resolution) + ", " +
                                  std::to_string(resolution) + "], got " + shape.dump());
    if (shape[0].get<int64_t>() > codec.num_coeffs())
      throw std::invalid_argument(f + ": " + shape[0].dump() + " channels but the codec has " +
                                  std::to_string(codec.num_coeffs()));
    const std::string cid = meta.value("codec_id", "");
    if (!cid.empty() && cid != id)
      throw std::invalid_argument(f + ": made with codec " + cid + ", not with this codec (" + id +
                                  "); rebuild the pool or pass the codec it was made with");
  }
}

GeometryTexture TextureDataset::get(size_t i, bool mirror) const {
  GeometryTexture t = read_texture(files_.at(i));
  return mirror ? mirror_texture(t, *codec_, bounds_) : t;
}

std::vector<size_t> TextureDataset::batch(uint64_t seed, uint64_t step, size_t batch_size) const {
  std::vector<size_t> out(batch_size);
  for (size_t j = 0; j < batch_size; ++j) {  // splitmix64 of (seed, step, j): independent of the thread count
    uint64_t z = seed * 0x9E3779B97F4A7C15ull + step * 0xBF58476D1CE4E5B9ull + j * 0x94D049BB133111EBull + 1;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    z ^= z >> 31;
    out[j] = size_t(z % files_.size());
  }
  return out;
}

std::vector<std::string> list_hair_files(const std::string& dir) {
  if (!fs::exists(dir)) throw std::invalid_argument(dir + ": no such directory");
  if (!fs::is_directory(dir)) throw std::invalid_argument(dir + ": not a directory (expected a folder of hair files)");
  std::vector<std::string> out;
  for (const auto& e : fs::directory_iterator(dir)) {
    const std::string ext = lower(e.path().extension().string());
    if (e.is_regular_file() && (ext == ".data" || ext == ".hair" || ext == ".ply")) out.push_back(e.path().string());
  }
  std::sort(out.begin(), out.end());
  if (out.empty()) throw std::invalid_argument(dir + ": holds no hair file (.data, .hair or .ply)");
  return out;
}

Strands load_training_strands(const std::string& path, Frame frame, SanitizeReport* report) {
  Strands s = read_hair(path);
  if (frame != Frame::Blender) convert_frame(s, frame, Frame::Blender);
  SanitizeReport local;
  SanitizeReport* rep = report ? report : &local;
  s = sanitize(s, 0.0f, rep);
  if (s.num_strands() == 0) throw std::invalid_argument(path + ": no usable strands (" + rep->summary() + ")");
  return resample(s, kStrandSamples);
}

size_t fit_hair_folder(const std::string& dir, const std::string& cache_dir, const Head& head, const StrandCodec& codec,
                       const HairFolderOptions& o, const ItemCallback& callback) {
  check_training_codec(codec, kMaxCoeffs, "fit_hair_folder");
  const std::vector<std::string> files = list_hair_files(dir);
  std::vector<uintmax_t> sizes;
  for (const std::string& f : files) {  // every file must read before the first (long) fit
    load_training_strands(f, o.frame);    // throws naming the file; the strands are read again to fit
    sizes.push_back(fs::file_size(f));
  }
  make_writable_dir(cache_dir);
  const std::string id = codec_id(codec);
  size_t fitted = 0, done = 0;
  const size_t total = files.size() * (o.mirror ? 2 : 1);
  for (size_t i = 0; i < files.size(); ++i) {
    const std::string stem = fs::path(files[i]).stem().string() + "_" + lower(fs::path(files[i]).extension().string().substr(1));
    std::map<std::string, std::string> want{{"source", fs::path(files[i]).filename().string()},
                                            {"source_size", std::to_string(sizes[i])},
                                            {"codec_id", id},
                                            {"frame", "blender"}};
    Strands strands;
    for (int m = 0; m < (o.mirror ? 2 : 1); ++m) {
      const std::string path = (fs::path(cache_dir) / (stem + (m ? "_mirror" : "") + ".safetensors")).string();
      auto meta = want;
      meta["mirrored"] = m ? "1" : "0";
      if (!cached_matches(path, meta, codec.num_coeffs(), o.fit.resolution)) {
        if (strands.num_strands() == 0) strands = load_training_strands(files[i], o.frame);
        const Strands& s = m ? mirror_strands(strands) : strands;
        const TextureFit fit = fit_texture(s, head, codec, o.fit);
        char buf[64];
        std::snprintf(buf, sizeof buf, "%.9g", fit.position_error_initial);
        meta["position_error_initial"] = buf;
        std::snprintf(buf, sizeof buf, "%.9g", fit.position_error_final);
        meta["position_error_final"] = buf;
        meta["strands"] = std::to_string(s.num_strands());
        meta["units"] = "m";
        write_texture(path, fit.texture, meta);
        ++fitted;
      }
      if (callback) callback(++done, total, path);
    }
  }
  return fitted;
}

}  // namespace perm::train
