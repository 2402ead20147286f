// Packs one message of each OpenIGTLink type the navi codec supports with
// the C++ reference library (Debian libopenigtlink-dev 1.11) and prints
// `NAME HEX` lines: the golden vectors of host/tests/igtl_codec.rs.
// Build: g++ -I/usr/include/openigtlink golden.cpp -lOpenIGTLink -o golden
#include <cstdio>
#include <cstring>
#include "igtlTransformMessage.h"
#include "igtlPositionMessage.h"
#include "igtlPointMessage.h"
#include "igtlStringMessage.h"
#include "igtlStatusMessage.h"
#include "igtlImageMessage.h"
#include "igtlTrackingDataMessage.h"
#include "igtlTimeStamp.h"

static void print(const char* name, igtl::MessageBase* m) {
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  ts->SetTime((igtlUint32)1700000000, (igtlUint32)500000000);
  m->SetTimeStamp(ts);
  m->Pack();
  const unsigned char* p = (const unsigned char*)m->GetPackPointer();
  printf("%s ", name);
  for (int i = 0; i < m->GetPackSize(); ++i) printf("%02x", p[i]);
  printf("\n");
}

int main() {
  {
    igtl::TransformMessage::Pointer m = igtl::TransformMessage::New();
    m->SetDeviceName("NeedleToRobot");
    igtl::Matrix4x4 t = {{0.0f, -1.0f, 0.0f, 10.5f},
                         {1.0f, 0.0f, 0.0f, -20.25f},
                         {0.0f, 0.0f, 1.0f, 300.125f},
                         {0.0f, 0.0f, 0.0f, 1.0f}};
    m->SetMatrix(t);
    print("TRANSFORM", m);
  }
  {
    igtl::PositionMessage::Pointer m = igtl::PositionMessage::New();
    m->SetDeviceName("Tool");
    m->SetPackType(igtl::PositionMessage::ALL);
    m->SetPosition(1.5f, -2.0f, 3.25f);
    m->SetQuaternion(0.0f, 0.0f, 0.6f, 0.8f);
    print("POSITION", m);
  }
  {
    igtl::PointMessage::Pointer m = igtl::PointMessage::New();
    m->SetDeviceName("Plan");
    igtl::PointElement::Pointer e = igtl::PointElement::New();
    e->SetName("Entry");
    e->SetGroupName("Fiducial");
    e->SetRGBA(255, 0, 0, 255);
    e->SetPosition(100.0f, 20.5f, -30.0f);
    e->SetRadius(2.5f);
    e->SetOwner("CT");
    m->AddPointElement(e);
    igtl::PointElement::Pointer t = igtl::PointElement::New();
    t->SetName("Target");
    t->SetGroupName("Fiducial");
    t->SetRGBA(0, 255, 0, 128);
    t->SetPosition(120.0f, 25.0f, -90.0f);
    t->SetRadius(1.0f);
    t->SetOwner("CT");
    m->AddPointElement(t);
    print("POINT", m);
  }
  {
    igtl::StringMessage::Pointer m = igtl::StringMessage::New();
    m->SetDeviceName("JointAngles");
    m->SetEncoding(3);
    m->SetString("q_rad 0.1 -0.2 0.3 0 0.5 -0.6");
    print("STRING", m);
  }
  {
    igtl::StatusMessage::Pointer m = igtl::StatusMessage::New();
    m->SetDeviceName("Arm");
    m->SetCode(igtl::StatusMessage::STATUS_DISABLED);
    m->SetSubCode(-2);
    m->SetErrorName("EStop");
    m->SetStatusString("arm stopped, brakes locked");
    print("STATUS", m);
  }
  {
    igtl::ImageMessage::Pointer m = igtl::ImageMessage::New();
    m->SetDeviceName("CT");
    int size[3] = {3, 2, 1};
    float spacing[3] = {0.5f, 0.5f, 2.0f};
    m->SetDimensions(size);
    m->SetSpacing(spacing);
    m->SetScalarType(igtl::ImageMessage::TYPE_UINT8);
    m->SetCoordinateSystem(igtl::ImageMessage::COORDINATE_LPS);
    m->SetOrigin(1.0f, 2.0f, 3.0f);
    m->AllocateScalars();
    unsigned char* px = (unsigned char*)m->GetScalarPointer();
    for (int i = 0; i < 6; ++i) px[i] = (unsigned char)(i * 40);
    print("IMAGE", m);
  }
  {
    igtl::GetTransformMessage::Pointer m = igtl::GetTransformMessage::New();
    m->SetDeviceName("NeedleToRobot");
    print("GET_TRANS", m);
  }
  {
    igtl::StartTrackingDataMessage::Pointer m = igtl::StartTrackingDataMessage::New();
    m->SetDeviceName("Tracker");
    m->SetResolution(50);
    m->SetCoordinateName("Robot");
    print("STT_TDATA", m);
  }
  {
    igtl::StopTrackingDataMessage::Pointer m = igtl::StopTrackingDataMessage::New();
    m->SetDeviceName("Tracker");
    print("STP_TDATA", m);
  }
  {
    igtl::RTSTrackingDataMessage::Pointer m = igtl::RTSTrackingDataMessage::New();
    m->SetDeviceName("Tracker");
    m->SetStatus(igtl::RTSTrackingDataMessage::STATUS_SUCCESS);
    print("RTS_TDATA", m);
  }
  return 0;
}
