// A client of `navi igtl serve` written with the C++ reference library
// (Debian libopenigtlink-dev 1.11), driven by host/tests/igtl_cpp.rs.
// It receives the stream (every message unpacked with the library's CRC
// check), sends POINT Entry/Target and expects the Plan STRING, sends one
// TRANSFORM, POSITION, STATUS and IMAGE (the bridge must decode, not
// refuse, them) and asks STATS. Prints `ANGLES ...`/`MATRIX ...` of one
// pair with one timestamp, `STATS ...`, one line per check and
// `N passed, N failed` last.
// Build: g++ -I/usr/include/openigtlink cpp_client.cpp -lOpenIGTLink
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include "igtlClientSocket.h"
#include "igtlImageMessage.h"
#include "igtlMessageHeader.h"
#include "igtlOSUtil.h"
#include "igtlPointMessage.h"
#include "igtlPositionMessage.h"
#include "igtlStatusMessage.h"
#include "igtlStringMessage.h"
#include "igtlTransformMessage.h"

static int passed = 0, failed = 0;
static void check(const char* name, bool ok, const std::string& detail = "") {
  if (ok) { ++passed; printf("ok   %s\n", name); }
  else { ++failed; printf("FAIL %s: %s\n", name, detail.c_str()); }
}

struct Seen {
  int transforms = 0, statuses = 0, angles = 0, crc_errors = 0;
  unsigned int angles_sec = 0, angles_frac = 0;
  std::string angles_text, plan, reply;
  bool pair_printed = false;
};

static void send(igtl::ClientSocket* s, igtl::MessageBase* m) {
  m->Pack();
  s->Send(m->GetPackPointer(), m->GetPackSize());
}

// Reads one message; false when the connection closed.
static bool receive(igtl::ClientSocket* s, Seen& seen) {
  igtl::MessageHeader::Pointer h = igtl::MessageHeader::New();
  h->InitPack();
  if (s->Receive(h->GetPackPointer(), h->GetPackSize()) != h->GetPackSize()) return false;
  h->Unpack();
  unsigned int sec = 0, frac = 0;
  h->GetTimeStamp(&sec, &frac);
  std::string type = h->GetDeviceType(), name = h->GetDeviceName();
  igtl::MessageBase::Pointer body;
  if (type == "TRANSFORM") {
    igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
    t->SetMessageHeader(h); t->AllocatePack();
    s->Receive(t->GetPackBodyPointer(), t->GetPackBodySize());
    if (!(t->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) { ++seen.crc_errors; return true; }
    if (name == "NeedleToRobot") {
      ++seen.transforms;
      if (!seen.pair_printed && seen.angles && sec == seen.angles_sec && frac == seen.angles_frac) {
        igtl::Matrix4x4 m; t->GetMatrix(m);
        printf("ANGLES %s\nMATRIX", seen.angles_text.c_str());
        for (int r = 0; r < 3; ++r) for (int c = 0; c < 4; ++c) printf(" %.9g", m[r][c]);
        printf("\n");
        seen.pair_printed = true;
      }
    }
  } else if (type == "STRING") {
    igtl::StringMessage::Pointer t = igtl::StringMessage::New();
    t->SetMessageHeader(h); t->AllocatePack();
    s->Receive(t->GetPackBodyPointer(), t->GetPackBodySize());
    if (!(t->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) { ++seen.crc_errors; return true; }
    if (name == "JointAngles") {
      ++seen.angles; seen.angles_text = t->GetString(); seen.angles_sec = sec; seen.angles_frac = frac;
    } else if (name == "Plan") {
      seen.plan = t->GetString();
    } else if (name == "Reply") {
      seen.reply = t->GetString();
    }
  } else if (type == "STATUS") {
    igtl::StatusMessage::Pointer t = igtl::StatusMessage::New();
    t->SetMessageHeader(h); t->AllocatePack();
    s->Receive(t->GetPackBodyPointer(), t->GetPackBodySize());
    if (!(t->Unpack(1) & igtl::MessageHeader::UNPACK_BODY)) { ++seen.crc_errors; return true; }
    if (name == "Arm") ++seen.statuses;
  } else {
    s->Skip(h->GetBodySizeToRead(), 0);
  }
  return true;
}

int main(int argc, char** argv) {
  if (argc != 2) { fprintf(stderr, "usage: cpp_client PORT\n"); return 2; }
  igtl::ClientSocket::Pointer s = igtl::ClientSocket::New();
  if (s->ConnectToServer("127.0.0.1", atoi(argv[1])) != 0) { printf("FAIL connect\n0 passed, 1 failed\n"); return 1; }
  s->SetReceiveTimeout(10000);
  Seen seen;
  while (seen.transforms < 30) if (!receive(s, seen)) break;
  check("receives NeedleToRobot TRANSFORMs", seen.transforms >= 30);
  check("receives JointAngles STRINGs", seen.angles > 0);
  check("receives the Arm STATUS", seen.statuses > 0);
  check("every CRC checks", seen.crc_errors == 0);
  check("one angles/transform pair with one timestamp", seen.pair_printed);

  igtl::PointMessage::Pointer p = igtl::PointMessage::New();
  p->SetDeviceName("Points");
  const char* names[2] = {"Entry", "Target"};
  float pos[2][3] = {{1805.0f, 5.0f, 65.0f}, {1847.4f, 5.0f, 107.4f}};
  for (int i = 0; i < 2; ++i) {
    igtl::PointElement::Pointer e = igtl::PointElement::New();
    e->SetName(names[i]); e->SetGroupName("Navi"); e->SetRGBA(255, 255, 0, 255);
    e->SetPosition(pos[i][0], pos[i][1], pos[i][2]); e->SetRadius(1.0f); e->SetOwner("");
    p->AddPointElement(e);
  }
  send(s, p);
  for (int i = 0; i < 2000 && seen.plan.empty(); ++i) if (!receive(s, seen)) break;
  check("Entry/Target POINT gets the Plan STRING", seen.plan.rfind("plan-", 0) == 0, seen.plan);

  // Messages the bridge does not act on: decoded and ignored, not refused.
  igtl::TransformMessage::Pointer t = igtl::TransformMessage::New();
  t->SetDeviceName("Other"); igtl::Matrix4x4 id; igtl::IdentityMatrix(id); t->SetMatrix(id); send(s, t);
  igtl::PositionMessage::Pointer po = igtl::PositionMessage::New();
  po->SetDeviceName("Tool"); po->SetPackType(igtl::PositionMessage::ALL);
  po->SetPosition(1, 2, 3); po->SetQuaternion(0, 0, 0, 1); send(s, po);
  igtl::StatusMessage::Pointer st = igtl::StatusMessage::New();
  st->SetDeviceName("Slicer"); st->SetCode(igtl::StatusMessage::STATUS_OK); st->SetStatusString("hello"); send(s, st);
  igtl::ImageMessage::Pointer im = igtl::ImageMessage::New();
  int size[3] = {4, 4, 1}; im->SetDimensions(size); im->SetScalarType(igtl::ImageMessage::TYPE_UINT16);
  im->SetDeviceName("CT"); im->AllocateScalars(); memset(im->GetScalarPointer(), 7, im->GetImageSize()); send(s, im);
  igtl::StringMessage::Pointer q = igtl::StringMessage::New();
  q->SetDeviceName("Command"); q->SetString("STATS"); send(s, q);
  for (int i = 0; i < 2000 && seen.reply.rfind("stats ", 0) != 0; ++i) if (!receive(s, seen)) break;
  printf("STATS %s\n", seen.reply.c_str());
  check("TRANSFORM, POSITION, STATUS, IMAGE from the C++ library are not refused",
        seen.reply.find("bad_input=0 ") != std::string::npos, seen.reply);
  s->CloseSocket();
  printf("%d passed, %d failed\n", passed, failed);
  return failed ? 1 : 0;
}
