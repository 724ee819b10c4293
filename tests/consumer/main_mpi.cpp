// A downstream program on the fcm::mpi component: every rank's number through the data-parallel communicator.
#include <fcm/train/mpi.hpp>

#include <cstdio>
#include <vector>

int main(int argc, char** argv) {
  fcm::train::MpiSession session(&argc, &argv);
  fcm::train::MpiCommunicator comm;
  const int mine = comm.rank();
  std::vector<int> all(static_cast<size_t>(comm.size()));
  comm.allgather(&mine, sizeof(mine), all.data());
  for (int r = 0; r < comm.size(); ++r)
    if (all[static_cast<size_t>(r)] != r) return 1;
  if (comm.rank() == 0) std::printf("%s\n", comm.describe().c_str());
  return 0;
}
