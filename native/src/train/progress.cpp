// Progress line, checkpoints (atomic, resumable) and texture contact sheets shared by the trainers.
#include "perm/train/progress.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <limits>
#include <stdexcept>

namespace fs = std::filesystem;

namespace perm::train {

ProgressLine::ProgressLine(uint64_t total_steps, std::string unit, double interval_s)
    : total_(total_steps), unit_(std::move(unit)), interval_(interval_s) {
  reset();
}

void ProgressLine::reset() {
  start_ = last_print_ = std::chrono::steady_clock::now();
  printed_ = false;
}

std::string ProgressLine::format_duration(double s) {
  if (!std::isfinite(s) || s < 0) return "?";
  char buf[32];
  const long long t = (long long)std::llround(s);
  if (t < 60) std::snprintf(buf, sizeof buf, "%llds", t);
  else if (t < 3600) std::snprintf(buf, sizeof buf, "%lldm%02llds", t / 60, t % 60);
  else std::snprintf(buf, sizeof buf, "%lldh%02lldm", t / 3600, (t % 3600) / 60);
  return buf;
}

std::string ProgressLine::format(uint64_t step, const std::vector<std::pair<std::string, double>>& losses,
                                 double items_done) const {
  const double el = std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
  std::string line = "step " + std::to_string(step) + "/" + std::to_string(total_);
  char buf[96];
  for (const auto& [name, v] : losses) {
    std::snprintf(buf, sizeof buf, "  %s %.4g", name.c_str(), v);
    line += buf;
  }
  const double rate = el > 0 ? items_done / el : 0.0;
  std::snprintf(buf, sizeof buf, "  %.3g %s/s", rate, unit_.c_str());
  line += buf;
  const double steps_per_s = el > 0 ? double(step) / el : 0.0;
  const double eta = step >= total_ ? 0.0 : steps_per_s > 0 ? double(total_ - step) / steps_per_s
                                                             : std::numeric_limits<double>::infinity();
  line += "  ETA " + format_duration(eta);
  return line;
}

void ProgressLine::print(uint64_t step, const std::vector<std::pair<std::string, double>>& losses, double items_done) {
  const auto now = std::chrono::steady_clock::now();
  const bool last = step >= total_;
  if (printed_ && !last && std::chrono::duration<double>(now - last_print_).count() < interval_) return;
  last_print_ = now;
  printed_ = true;
  std::fprintf(stderr, "\r%s   %s", format(step, losses, items_done).c_str(), last ? "\n" : "");
  std::fflush(stderr);
}

void write_checkpoint(const std::string& path, const Checkpoint& c) {
  TensorFile f;
  f.tensors = c.tensors;
  f.metadata["format"] = "perm-checkpoint";
  f.metadata["version"] = "1";
  f.metadata["step"] = std::to_string(c.step);
  f.metadata["state"] = c.state_json;
  write_safetensors(path, f);  // temporary file + rename
}

Checkpoint read_checkpoint(const std::string& path) {
  TensorFile f = read_safetensors(path);
  auto fmt = f.metadata.find("format");
  if (fmt == f.metadata.end() || fmt->second != "perm-checkpoint")
    throw std::invalid_argument(path + ": not a Perm checkpoint (metadata 'format' must be 'perm-checkpoint')");
  Checkpoint c;
  try {
    size_t used = 0;
    const std::string& s = f.metadata.at("step");
    c.step = std::stoull(s, &used);
    if (used != s.size()) throw std::invalid_argument("");
  } catch (const std::exception&) {
    throw std::invalid_argument(path + ": metadata 'step' missing or not a non-negative integer");
  }
  auto st = f.metadata.find("state");
  c.state_json = st == f.metadata.end() ? "{}" : st->second;
  c.tensors = std::move(f.tensors);
  return c;
}

std::string checkpoint_path(const std::string& dir, const std::string& prefix, uint64_t step) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "_%08llu.safetensors", static_cast<unsigned long long>(step));
  return (fs::path(dir) / (prefix + buf)).string();
}

namespace {
// (step, path) of every checkpoint of prefix in dir, ascending by step.
std::vector<std::pair<uint64_t, std::string>> checkpoints(const std::string& dir, const std::string& prefix) {
  std::vector<std::pair<uint64_t, std::string>> out;
  if (!fs::is_directory(dir)) return out;
  const std::string head = prefix + "_", tail = ".safetensors";
  for (const auto& e : fs::directory_iterator(dir)) {
    const std::string name = e.path().filename().string();
    if (!e.is_regular_file() || name.size() <= head.size() + tail.size() || name.compare(0, head.size(), head) != 0 ||
        name.compare(name.size() - tail.size(), tail.size(), tail) != 0)
      continue;
    const std::string digits = name.substr(head.size(), name.size() - head.size() - tail.size());
    if (digits.empty() || !std::all_of(digits.begin(), digits.end(), [](char ch) { return ch >= '0' && ch <= '9'; }))
      continue;
    out.push_back({std::stoull(digits), e.path().string()});
  }
  std::sort(out.begin(), out.end());
  return out;
}
}  // namespace

std::string latest_checkpoint(const std::string& dir, const std::string& prefix) {
  const auto all = checkpoints(dir, prefix);
  return all.empty() ? std::string() : all.back().second;
}

void prune_checkpoints(const std::string& dir, const std::string& prefix, size_t keep) {
  const auto all = checkpoints(dir, prefix);
  for (size_t i = 0; i + keep < all.size(); ++i) std::remove(all[i].second.c_str());
}

Image texture_contact_sheet(const std::vector<GeometryTexture>& textures, const std::vector<int>& channels, int tile) {
  if (textures.empty()) throw std::invalid_argument("texture_contact_sheet: no textures");
  if (tile < 4 || tile > 2048) throw std::invalid_argument("texture_contact_sheet: tile must be in [4, 2048] pixels");
  constexpr int gap = 2;
  const int cols = int(channels.size()) + 1, rows = int(textures.size());
  Image img;
  img.width = cols * tile + (cols + 1) * gap;
  img.height = rows * tile + (rows + 1) * gap;
  img.channels = 3;
  img.pixels.assign(size_t(img.width) * img.height * 3, 255);
  for (int r = 0; r < rows; ++r) {
    const GeometryTexture& t = textures[size_t(r)];
    const size_t HW = size_t(t.height) * t.width;
    if (t.height < 1 || t.width < 1 || t.coeffs.size() != size_t(t.channels) * HW || t.mask.size() != HW)
      throw std::invalid_argument("texture_contact_sheet: texture " + std::to_string(r) + " has inconsistent sizes");
    for (int c = 0; c < cols; ++c) {
      const bool is_mask = c == cols - 1;
      const int ch = is_mask ? 0 : channels[size_t(c)];
      if (!is_mask && (ch < 0 || ch >= t.channels))
        throw std::invalid_argument("texture_contact_sheet: channel " + std::to_string(ch) + " outside texture " +
                                    std::to_string(r) + "'s " + std::to_string(t.channels) + " channels");
      float lo = std::numeric_limits<float>::infinity(), hi = -lo;
      if (!is_mask)
        for (size_t p = 0; p < HW; ++p)
          if (t.mask[p]) lo = std::min(lo, t.coeffs[size_t(ch) * HW + p]), hi = std::max(hi, t.coeffs[size_t(ch) * HW + p]);
      const float scale = hi > lo ? 255.0f / (hi - lo) : 0.0f;
      const int x0 = gap + c * (tile + gap), y0 = gap + r * (tile + gap);
      for (int y = 0; y < tile; ++y)
        for (int x = 0; x < tile; ++x) {
          const size_t p = size_t(std::min(t.height - 1, y * t.height / tile)) * t.width +
                           size_t(std::min(t.width - 1, x * t.width / tile));
          uint8_t* px = &img.pixels[(size_t(y0 + y) * img.width + size_t(x0 + x)) * 3];
          if (is_mask) {
            px[0] = px[1] = px[2] = t.mask[p] ? 255 : 0;
          } else if (!t.mask[p]) {
            px[0] = 10, px[1] = 20, px[2] = 60;  // bald: dark blue
          } else {
            const float v = (t.coeffs[size_t(ch) * HW + p] - lo) * scale;
            px[0] = px[1] = px[2] = uint8_t(std::min(255.0f, std::max(0.0f, v + 0.5f)));
          }
        }
    }
  }
  return img;
}

}  // namespace perm::train
