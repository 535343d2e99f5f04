// Atomic file writes (perm/file.h): mkstemp in the target's directory, write, fsync, rename.
#include "perm/file.h"

#include <cerrno>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <stdexcept>
#include <string>
#include <vector>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

namespace perm {
namespace {

std::string dir_of(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  if (slash == std::string::npos) return ".";
  if (slash == 0) return "/";
  return path.substr(0, slash);
}

std::string base_of(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  return slash == std::string::npos ? path : path.substr(slash + 1);
}

[[noreturn]] void fail(const std::string& path, const std::string& what, int err) {
  std::string msg = path + ": " + what;
  if (err) msg += " (" + std::string(std::strerror(err)) + ")";
  if (err == EFBIG || err == ENOSPC || err == EDQUOT) msg += "; nothing was replaced";
  throw std::runtime_error(msg);
}

mode_t current_umask() {
  const mode_t m = ::umask(0);  // the only portable way to read it; restored at once
  ::umask(m);
  return m;
}

}  // namespace

AtomicFile::AtomicFile(const std::string& path) : path_(path) {
  if (path.empty()) throw std::runtime_error("output path is empty");
  struct stat st {};
  mode_t mode = 0666 & ~current_umask();
  if (::lstat(path.c_str(), &st) == 0) {
    if (S_ISDIR(st.st_mode)) fail(path, "is a directory, not a file", 0);
    if (S_ISREG(st.st_mode)) mode = st.st_mode & 07777;
  }
  // "<dir>/.<name>.XXXXXX": hidden, in the same file system as the target (rename must not cross one).
  std::string pattern = dir_of(path) + "/." + base_of(path) + ".XXXXXX";
  std::vector<char> buf(pattern.begin(), pattern.end());
  buf.push_back('\0');
  fd_ = ::mkostemp(buf.data(), O_CLOEXEC);  // O_CREAT | O_EXCL, mode 0600
  if (fd_ < 0) fail(path, "cannot create a file in '" + dir_of(path) + "'", errno);
  tmp_.assign(buf.data());
  if (::fchmod(fd_, mode) != 0) {
    const int err = errno;
    abandon();
    fail(path, "cannot set the file mode", err);
  }
}

AtomicFile::~AtomicFile() { abandon(); }

void AtomicFile::abandon() noexcept {
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
  if (!tmp_.empty()) ::unlink(tmp_.c_str());
  tmp_.clear();
}

void AtomicFile::write(const void* data, size_t size) {
  if (fd_ < 0) throw std::logic_error(path_ + ": write after commit");
  const char* p = static_cast<const char*>(data);
  while (size > 0) {
    const ssize_t n = ::write(fd_, p, size < (size_t(1) << 30) ? size : (size_t(1) << 30));
    if (n < 0) {
      if (errno == EINTR) continue;
      const int err = errno;
      abandon();
      fail(path_, "write error", err);
    }
    p += n;
    size -= size_t(n);
  }
}

void AtomicFile::commit() {
  if (fd_ < 0) throw std::logic_error(path_ + ": commit twice");
  if (::fsync(fd_) != 0) {
    const int err = errno;
    abandon();
    fail(path_, "cannot flush to disk", err);
  }
  const int fd = fd_;
  fd_ = -1;
  if (::close(fd) != 0) {
    const int err = errno;
    abandon();
    fail(path_, "write error on close", err);
  }
  if (::rename(tmp_.c_str(), path_.c_str()) != 0) {
    const int err = errno;
    abandon();
    fail(path_, "cannot move the new file into place", err);
  }
  tmp_.clear();
  // The rename is durable once the directory is: best effort (some file systems refuse fsync on a directory).
  const int dfd = ::open(dir_of(path_).c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    (void)::fsync(dfd);  // a failure here loses nothing: the data and the rename are already done
    ::close(dfd);
  }
}

void write_file_atomic(const std::string& path, const void* data, size_t size) {
  AtomicFile f(path);
  f.write(data, size);
  f.commit();
}

std::string read_file(const std::string& path, size_t max_bytes, const std::string& what) {
  const int fd = ::open(path.c_str(), O_RDONLY | O_NONBLOCK | O_CLOEXEC);
  if (fd < 0) {
    const int err = errno;
    throw std::runtime_error(path + ": cannot open the " + what + " (" + std::strerror(err) + ")");
  }
  struct stat st {};
  if (::fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    const bool dir = S_ISDIR(st.st_mode);
    ::close(fd);
    throw std::runtime_error(path + ": the " + what + " is " +
                             (dir ? "a directory" : "not a regular file (a pipe, device or socket)"));
  }
  if (uint64_t(st.st_size) > max_bytes) {
    ::close(fd);
    throw std::runtime_error(path + ": the " + what + " is " + std::to_string(st.st_size) + " bytes; at most " +
                             std::to_string(max_bytes) + " are read");
  }
  std::string out(size_t(st.st_size), '\0');
  size_t got = 0;
  while (got < out.size()) {
    const ssize_t n = ::read(fd, &out[got], out.size() - got);
    if (n < 0 && errno == EINTR) continue;
    if (n < 0) {
      const int err = errno;
      ::close(fd);
      throw std::runtime_error(path + ": read error in the " + what + " (" + std::strerror(err) + ")");
    }
    if (n == 0) break;  // the file shrank while we read
    got += size_t(n);
  }
  ::close(fd);
  out.resize(got);
  return out;
}

void check_writable(const std::string& path) {
  if (path.empty()) throw std::runtime_error("output path is empty");
  struct stat st {};
  if (::stat(path.c_str(), &st) == 0 && S_ISDIR(st.st_mode)) fail(path, "is a directory, not a file", 0);
  const std::string dir = dir_of(path);
  if (::stat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode)) fail(path, "its folder '" + dir + "' does not exist", 0);
  if (::access(dir.c_str(), W_OK) != 0) fail(path, "its folder '" + dir + "' is not writable", errno);
}

void make_writable_dir(const std::string& dir) {
  std::error_code ec;
  std::filesystem::create_directories(dir, ec);
  struct stat st {};
  if (::stat(dir.c_str(), &st) != 0 || !S_ISDIR(st.st_mode))
    fail(dir, "cannot create the output directory" + (ec ? " (" + ec.message() + ")" : std::string(" (not a directory)")), 0);
  if (::access(dir.c_str(), W_OK | X_OK) != 0) fail(dir, "the output directory is not writable", errno);
}

}  // namespace perm
