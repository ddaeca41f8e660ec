# Headless Service: DNS returns one A record per ready pod, so a gRPC client with the round_robin
# policy (target dns:///lanet-headless.<namespace>.svc.cluster.local:50051) balances every request.
apiVersion: v1
kind: Service
metadata:
  name: lanet-headless
  labels:
    app.kubernetes.io/name: lanet
spec:
  clusterIP: None
  # Only ready pods: a draining pod (NOT_SERVING) drops out of DNS.
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: lanet
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC over TLS (HTTP/2 with ALPN h2); without LANET_TLS_* it would be kubernetes.io/h2c.
      appProtocol: https
