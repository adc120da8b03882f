"""Robot-side client for the Act / Think / Abstain gateway. Light dependencies: grpcio, protobuf, numpy."""
