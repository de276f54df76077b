#include "mapped_file.hpp"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>

namespace nbvh {
namespace {

// Closes a descriptor on every path out of open().
struct FileDescriptor {
  int fd = -1;
  ~FileDescriptor() {
    if (fd >= 0) ::close(fd);
  }
};

std::string os_error(const std::string& path, int err) { return "cannot read " + path + ": " + std::strerror(err); }

}  // namespace

std::unique_ptr<MappedFile> MappedFile::open(const std::string& path, std::uint64_t max_bytes) {
  FileDescriptor file;
  do {
    file.fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  } while (file.fd < 0 && errno == EINTR);
  if (file.fd < 0) throw Error(Status::unreadable, os_error(path, errno));
  struct stat st;
  if (::fstat(file.fd, &st) != 0) throw Error(Status::unreadable, os_error(path, errno));
  if (S_ISDIR(st.st_mode)) throw Error(Status::unreadable, os_error(path, EISDIR));
  if (!S_ISREG(st.st_mode)) throw Error(Status::unreadable, "cannot read " + path + ": not a regular file");
  const auto size = static_cast<std::uint64_t>(st.st_size);
  if (size == 0) throw Error(Status::truncated, path + " is empty");
  if (size > max_bytes)
    throw Error(Status::too_large,
                "bundle is " + std::to_string(size) + " bytes, over the limit of " + std::to_string(max_bytes));
  if (size > SIZE_MAX) throw Error(Status::too_large, "bundle does not fit the address space");
  void* p = ::mmap(nullptr, static_cast<std::size_t>(size), PROT_READ, MAP_PRIVATE, file.fd, 0);
  if (p == MAP_FAILED) throw Error(Status::unreadable, os_error(path, errno));
  ::madvise(p, static_cast<std::size_t>(size), MADV_WILLNEED);
  return std::make_unique<MappedFile>(Key{}, static_cast<const std::uint8_t*>(p), static_cast<std::size_t>(size));
}

MappedFile::~MappedFile() {
  if (data_) ::munmap(const_cast<std::uint8_t*>(data_), size_);
}

}  // namespace nbvh
