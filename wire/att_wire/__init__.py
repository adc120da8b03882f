"""The Act / Think / Abstain wire: the att.v1 messages (pb), typed tensors, observations and a client per
service (att_wire.client). Needs only grpcio, protobuf and numpy."""
