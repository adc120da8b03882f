"""Generated protobuf and gRPC code for att.v1 (see proto/). Do not edit the *_pb2* files; run `make proto`."""
