"""The X-IL wire contract: generated gRPC stubs (``xil.v1``) and the tensor codec.

Clients and the server both import this package; it needs only grpcio, protobuf and numpy.
"""
