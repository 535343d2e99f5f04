// Writing files without ever destroying the user's: every writer of the library and the CLI goes through here.
//
// A write goes to a new file created with O_CREAT | O_EXCL under an unpredictable name in the target's own
// directory (mkstemp), is flushed to disk (fsync), and is renamed over the target. On any failure (disk full,
// RLIMIT_FSIZE, a read-only directory, an exception while the content is produced) the temporary file is
// removed and the target is exactly what it was. A symlink at the target is replaced by the new file, never
// followed; the temporary name cannot be pre-planted (O_EXCL). The new file gets the permission bits of the
// file it replaces, else 0666 & ~umask, as a plain open() would.
#pragma once

#include <cstddef>
#include <string>

namespace perm {

// Writes bytes to `path` so that the old file survives any failure (see above): a new file under an
// unpredictable name (O_EXCL) in path's folder, fsync, rename over path; a symlink at path is replaced, not
// followed; the mode of the file replaced is kept. The error names `path` and the cause (disk full, file size
// limit, ...); the target is untouched then.
// C++: `size` bytes at `data`; throws std::runtime_error.
// Python: raises RuntimeError.
void write_file_atomic(const std::string& path, const void* data, size_t size);
inline void write_file_atomic(const std::string& path, const std::string& content) {
  write_file_atomic(path, content.data(), content.size());
}

// The same for writers that produce their content in pieces: open, write() any number of times, commit().
// Destroyed without commit() (an exception on the way), it removes its temporary file and leaves the target.
class AtomicFile {
 public:
  explicit AtomicFile(const std::string& path);
  ~AtomicFile();
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;

  void write(const void* data, size_t size);
  void write(const std::string& s) { write(s.data(), s.size()); }
  // fsync, close and rename over the target. Throws (and cleans up) on failure.
  void commit();
  const std::string& path() const { return path_; }

 private:
  void abandon() noexcept;
  std::string path_, tmp_;
  int fd_ = -1;
};

// The whole content of `path`, at most `max_bytes` long. Refuses, naming `what` and the path, before reading
// or allocating anything: a directory, anything but a regular file (a FIFO would block, /dev/zero never ends),
// a file larger than max_bytes. Opened non-blocking, so a FIFO never hangs the caller.
std::string read_file(const std::string& path, size_t max_bytes, const std::string& what);

// Throws std::runtime_error unless `path` can be written: its directory exists and is writable, and `path`
// is not a directory. Commands call it before long work so that a bad --out fails at once, not after it.
void check_writable(const std::string& path);
// An output directory: created with its parents when missing, then checked to be a writable directory (no file
// is created in it). Throws std::runtime_error naming `dir` and why.
void make_writable_dir(const std::string& dir);

}  // namespace perm
