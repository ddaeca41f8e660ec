"""The generated protobuf and gRPC modules under short names (regenerate with tools/generate_proto.py)."""

from lanet_client._proto.lanet.v1 import predictor_pb2 as predictor
from lanet_client._proto.lanet.v1 import predictor_pb2_grpc as predictor_grpc
from lanet_client._proto.lanet.v1 import scene_pb2 as scene

__all__ = ["predictor", "predictor_grpc", "scene"]
