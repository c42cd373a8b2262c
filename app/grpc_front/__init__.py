"""The Open Inference Protocol over gRPC (KServe v2 ``inference.GRPCInferenceService``): a thin
front end over the same registry, batcher and :mod:`app.inference` core as ``/v2`` over HTTP.

:mod:`.codec` turns protobuf messages into :class:`app.oip.InferRequest` and output tensors back
into ``raw_output_contents``; :mod:`.servicer` answers the six methods; :mod:`.server` runs a
``grpc.aio`` server on ``SSP_GRPC_PORT`` inside each worker's event loop.

The service definition is the published one as Triton's client ships it generated
(``tritonclient.grpc.service_pb2``; Triton's ``grpc_service.proto`` is KServe's
``grpc_predict_v2.proto`` plus Triton's extensions, which answer UNIMPLEMENTED here).
"""
