// Training data: geometry textures from the groom engine (on the fly or a cached pool on disk), from
// folders of hair files (resampled, fitted, cached), held-out styles fixed by seed, and disentanglement
// pairs. Every check of the inputs (folders, files, codec) runs before any long work starts.
// Frame: ours (metres, +Z up, face toward -Y); textures use the head's scalp bounds.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "perm/groom.h"
#include "perm/io.h"
#include "perm/scalp.h"
#include "perm/texture.h"
#include "perm/texture_fit.h"

namespace perm {
class Head;
class StrandCodec;
}  // namespace perm

namespace perm::train {

// ---- seeds: training and held-out styles never meet ----------------------------------------------------
// Training style i has seed i (i < kHeldOutSeedBase); held-out style i has seed kHeldOutSeedBase + i.
constexpr uint64_t kHeldOutSeedBase = 1000000000ull;
// Seed of training style `index`; index >= kHeldOutSeedBase (HELD_OUT_SEED_BASE in Python) is out of range
// (std::out_of_range, IndexError in Python).
uint64_t training_seed(uint64_t index);
// Seed of held-out style `index` (never trained on); index past 2^63 is out of range (IndexError in Python).
uint64_t held_out_seed(uint64_t index);
bool is_held_out_seed(uint64_t seed);

// ---- disentanglement pairs ---------------------------------------------------------------------------
// The style of `seed`, the same haircut with other curls (global parameters and strand seed shared) and
// the same curls on another haircut (local parameters shared). Same rule as `perm groom dataset --pairs`.
struct GroomPair {
  groom::Style base, other_curls, other_haircut;
};
// Disentanglement pair: (style, same haircut other curls, same curls other haircut) as JSON.
GroomPair groom_pair(uint64_t seed);

// ---- textures from the groom engine ----------------------------------------------------------------
// Textures of styles drawn by seed: fresh styles on the fly (texture(i)), or a pool written to disk once.
// The head and codec must outlive the source.
class GroomTextureSource {
 public:
  // held_out: index i means held_out_seed(i) instead of training_seed(i). resolution in [2, 4096].
  GroomTextureSource(const Head& head, const StrandCodec& codec, int resolution = 256, bool held_out = false);
  uint64_t seed(uint64_t index) const { return held_out_ ? held_out_seed(index) : training_seed(index); }
  groom::Style style(uint64_t index) const;
  GeometryTexture texture(uint64_t index) const;          // K x R x R, made with no fitting
  GeometryTexture texture(const groom::Style& style) const;
  int resolution() const { return texels_.resolution; }
  const StrandCodec& codec() const { return *codec_; }

 private:
  const Head* head_;
  const StrandCodec* codec_;
  groom::Environment env_;
  TexelRoots texels_;
  bool held_out_;
};

// Progress of a long loop: (done, total, name of the item just finished).
using ItemCallback = std::function<void(size_t done, size_t total, const std::string& item)>;

// Writes dir/texture_<seed>.safetensors for source indices [first, first + count) and returns how many were made;
// files already there with the right seed, resolution and codec are kept (resumable: an interrupted run continues
// where it stopped; writes are atomic, so no half file survives).
size_t build_texture_pool(const std::string& dir, const GroomTextureSource& source, uint64_t first, uint64_t count,
                          const ItemCallback& callback = nullptr);
// The texture files of a pool or cache (sorted); throws std::invalid_argument if dir is missing or holds none.
std::vector<std::string> list_texture_files(const std::string& dir);

// The textures of a pool or cache folder for a trainer: every file's header is checked up front (channels,
// resolution, and the codec id where the file records one), textures are read on demand, optionally mirrored
// through x = 0 (augmentation). Indices are those of list_texture_files(dir).
// Python: get(i, mirror) reads one texture as (coeffs (K, R, R), mask (R, R)); batch(seed, step, n) gives
// deterministic indices.
class TextureDataset {
 public:
  // channels/resolution: what the trainer needs (the codec must have >= channels coefficients).
  TextureDataset(const std::string& dir, const StrandCodec& codec, const ScalpBounds& bounds, int resolution);
  size_t size() const { return files_.size(); }
  const std::string& file(size_t i) const { return files_.at(i); }
  GeometryTexture get(size_t i, bool mirror = false) const;
  // Deterministic batch of indices for a step: the same (seed, step) always gives the same items.
  std::vector<size_t> batch(uint64_t seed, uint64_t step, size_t batch_size) const;

 private:
  std::vector<std::string> files_;
  const StrandCodec* codec_;
  ScalpBounds bounds_;
  int resolution_;
};

// ---- textures from hair files ------------------------------------------------------------------------

// Hair files (.data .hair .ply) directly in dir, sorted. Throws std::invalid_argument (ValueError in Python) if
// dir is missing, not a directory or holds no hair file (naming the extensions looked for).
std::vector<std::string> list_hair_files(const std::string& dir);

// A hair file as training strands: read, converted from `frame` to ours, sanitized (drops strands with < 2
// points, non-finite points or zero length), resampled to 100 points. Throws naming the file if nothing usable
// remains.
Strands load_training_strands(const std::string& path, Frame frame = Frame::Blender, SanitizeReport* report = nullptr);

// Checks that the codec can make training textures on our head: in the Blender frame (ours), metres, with at
// least `min_coeffs` coefficients. Throws std::invalid_argument (ValueError in Python) naming `what` and the
// mismatch.
void check_training_codec(const StrandCodec& codec, int min_coeffs, const std::string& what = "codec");

struct HairFolderOptions {
  Frame frame = Frame::Blender;  // frame of the hair files
  bool mirror = false;           // also write <stem>_mirror.safetensors (mirror augmentation)
  TextureFitOptions fit;
};

// Fits a texture to every hair file of `dir` into cache_dir/<stem>.safetensors (metadata: source file, size, codec
// id, position errors before/after). First every file is read and checked (so a bad file fails before any
// fitting), then fitting runs; cached files whose source size, codec id and resolution match are kept. Returns the
// number of textures fitted now.
size_t fit_hair_folder(const std::string& dir, const std::string& cache_dir, const Head& head, const StrandCodec& codec,
                       const HairFolderOptions& options = {}, const ItemCallback& callback = nullptr);

// A short identifier of a codec's numbers (hash of its basis), stored with cached textures.
std::string codec_id(const StrandCodec& codec);

}  // namespace perm::train
