# ClusterIP Service: one virtual IP. kube-proxy balances per *connection*, and a gRPC client keeps one
# HTTP/2 connection, so behind this Service one client talks to one pod. Use it with an L7 proxy or
# mesh that balances per request; plain clients should use lanet-headless (README, "Scaling out").
apiVersion: v1
kind: Service
metadata:
  name: lanet
  labels:
    app.kubernetes.io/name: lanet
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lanet
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC over TLS (HTTP/2 with ALPN h2); without LANET_TLS_* it would be kubernetes.io/h2c.
      appProtocol: https
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
