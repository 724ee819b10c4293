// The MPI implementation of fcm::train::Communicator (fcm/train/data_parallel.hpp), for `mpirun -np N`.
// Needs <mpi.h> and MPI's libraries: link the optional CMake target fcm::mpi (find_package(fcm COMPONENTS
// mpi)), which the rest of fcm does not need. docs/distributed.md has the launch, hostfile and batch rules.
#pragma once

#if !__has_include(<mpi.h>)
#error "fcm/train/mpi.hpp needs MPI's <mpi.h>: link the fcm::mpi CMake target (Debian: apt install libopenmpi-dev), or use fcm::train::SingleProcess"
#endif

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/train/data_parallel.hpp"

#include <mpi.h>

#include <algorithm>
#include <climits>
#include <cstddef>
#include <cstdlib>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::train {

// True when this process was started by an MPI launcher (mpirun / mpiexec / srun with PMI / PMIx), so a
// tool can decide to initialise MPI only then (a plain launch stays a single process without MPI).
inline bool launched_by_mpi() {
  for (const char* v : {"OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "PMI_RANK", "PMI_SIZE", "MPI_LOCALNRANKS"})
    if (std::getenv(v) != nullptr) return true;
  return false;
}

// MPI_Init on construction (unless MPI is initialised already), MPI_Finalize on destruction: one per process.
class MpiSession {
 public:
  MpiSession(int* argc, char*** argv) {
    int initialized = 0;
    MPI_Initialized(&initialized);
    if (!initialized) {
      if (MPI_Init(argc, argv) != MPI_SUCCESS) throw Error("MPI_Init failed");
      owns_ = true;
    }
  }
  MpiSession(const MpiSession&) = delete;
  MpiSession& operator=(const MpiSession&) = delete;
  ~MpiSession() {
    int finalized = 0;
    MPI_Finalized(&finalized);
    if (owns_ && !finalized) MPI_Finalize();
  }

 private:
  bool owns_ = false;
};

class MpiCommunicator final : public Communicator {
 public:
  // MPI must be initialised (MpiSession). Errors of MPI calls are fatal (MPI_ERRORS_ARE_FATAL, the default):
  // a rank that dies makes the others' next collective fail and mpirun end the whole job.
  explicit MpiCommunicator(MPI_Comm comm = MPI_COMM_WORLD) : comm_(comm) {
    MPI_Comm_rank(comm_, &rank_);
    MPI_Comm_size(comm_, &size_);
  }

  int rank() const override { return rank_; }
  int size() const override { return size_; }

  void allgather(const void* in, std::size_t bytes, void* out) override {
    if (bytes <= static_cast<std::size_t>(INT_MAX)) {
      MPI_Allgather(in, static_cast<int>(bytes), MPI_BYTE, out, static_cast<int>(bytes), MPI_BYTE, comm_);
      return;
    }
    // Larger than an int count: in chunks, each rank's chunk c landing at its place in `out`.
    const std::size_t chunk = std::size_t{1} << 30;
    std::vector<char> part(chunk * static_cast<std::size_t>(size_));
    for (std::size_t at = 0; at < bytes; at += chunk) {
      const std::size_t len = std::min(chunk, bytes - at);
      MPI_Allgather(static_cast<const char*>(in) + at, static_cast<int>(len), MPI_BYTE, part.data(),
                    static_cast<int>(len), MPI_BYTE, comm_);
      for (int r = 0; r < size_; ++r)
        std::copy(part.data() + static_cast<std::size_t>(r) * len, part.data() + static_cast<std::size_t>(r + 1) * len,
                  static_cast<char*>(out) + static_cast<std::size_t>(r) * bytes + at);
    }
  }

  void allreduce_sum(float* data, std::size_t n) override { reduce(data, n, MPI_FLOAT); }
  void allreduce_sum(double* data, std::size_t n) override { reduce(data, n, MPI_DOUBLE); }

  std::string describe() const override {
    char version[MPI_MAX_LIBRARY_VERSION_STRING];
    int len = 0;
    MPI_Get_library_version(version, &len);
    std::string v(version, static_cast<std::size_t>(len));
    v = v.substr(0, v.find_first_of(",\n"));
    return "MPI, " + std::to_string(size_) + " ranks (" + v + ")";
  }

 private:
  template <class P>
  void reduce(P* data, std::size_t n, MPI_Datatype type) {
    for (std::size_t at = 0; at < n; at += static_cast<std::size_t>(INT_MAX)) {
      const std::size_t len = std::min(n - at, static_cast<std::size_t>(INT_MAX));
      MPI_Allreduce(MPI_IN_PLACE, data + at, static_cast<int>(len), type, MPI_SUM, comm_);
    }
  }

  MPI_Comm comm_;
  int rank_ = 0, size_ = 1;
};

}  // namespace fcm::train
