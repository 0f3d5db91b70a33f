from crt6d.proto.crt6d.v1 import pose_pb2 as _pose_pb2
from google.protobuf import descriptor as _descriptor
from typing import ClassVar as _ClassVar

DESCRIPTOR: _descriptor.FileDescriptor
