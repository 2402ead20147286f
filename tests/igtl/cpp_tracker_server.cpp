// A tracker server written with the C++ reference library (Debian
// libopenigtlink-dev 1.11), PlusServer's convention (TRANSFORM per tool),
// for `navi igtl track` (driven by host/tests/igtl_cpp.rs). Prints
// `port N` once listening (any free port), accepts one client, sends:
//   MarkerToTracker  t = 2000 + 0.25 s  (a 90-degree turn about z, exact in f32)
//   PatientToTracker t = 2000 + 0.5 s   (identity rotation, translation)
//   MarkerToTracker  t = 2000 + 0.75 s  with one corrupted body byte (bad CRC)
//   PatientToTracker t = 2001 s
// then closes. Timestamps are given as (sec, frac) so they are exact.
// Build: g++ -I/usr/include/openigtlink cpp_tracker_server.cpp -lOpenIGTLink
#include <cstdio>
#include <cstring>
#include "igtlOSUtil.h"
#include "igtlServerSocket.h"
#include "igtlTransformMessage.h"

static void pack(igtl::TransformMessage::Pointer& m, const char* name, float (*t)[4],
                 unsigned int sec, unsigned int frac) {
  m->SetDeviceName(name);
  igtl::Matrix4x4 mat;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) mat[r][c] = t[r][c];
  m->SetMatrix(mat);
  m->SetTimeStamp(sec, frac);
  m->Pack();
}

int main() {
  igtl::ServerSocket::Pointer server = igtl::ServerSocket::New();
  if (server->CreateServer(0) < 0) { printf("cannot listen\n"); return 1; }
  printf("port %d\n", server->GetServerPort());
  fflush(stdout);
  igtl::Socket::Pointer s;
  for (int i = 0; i < 300 && !s.IsNotNull(); ++i) s = server->WaitForConnection(100);
  if (!s.IsNotNull()) { printf("no client\n"); return 1; }
  float rot_z[4][4] = {{0, -1, 0, 12.5f}, {1, 0, 0, -30.25f}, {0, 0, 1, 1500.125f}, {0, 0, 0, 1}};
  float shift[4][4] = {{1, 0, 0, -100}, {0, 1, 0, 0.5f}, {0, 0, 1, 2000}, {0, 0, 0, 1}};
  igtl::TransformMessage::Pointer m = igtl::TransformMessage::New();
  pack(m, "MarkerToTracker", rot_z, 2000, 0x40000000u);
  s->Send(m->GetPackPointer(), m->GetPackSize());
  pack(m, "PatientToTracker", shift, 2000, 0x80000000u);
  s->Send(m->GetPackPointer(), m->GetPackSize());
  pack(m, "MarkerToTracker", rot_z, 2000, 0xC0000000u);
  // Corrupt one byte of the body: the CRC no longer matches.
  unsigned char* body = (unsigned char*)m->GetPackBodyPointer();
  body[0] ^= 0x40;
  s->Send(m->GetPackPointer(), m->GetPackSize());
  pack(m, "PatientToTracker", shift, 2001, 0);
  s->Send(m->GetPackPointer(), m->GetPackSize());
  igtl::Sleep(500);
  s->CloseSocket();
  printf("sent 4\n");
  return 0;
}
