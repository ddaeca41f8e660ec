# Settings of `lanet serve` (each flag has its LANET_* variable; `lanet serve --help` lists them).
apiVersion: v1
kind: ConfigMap
metadata:
  name: lanet-config
  labels:
    app.kubernetes.io/name: lanet
data:
  # Every interface: the kubelet, the Services and Prometheus reach the pod by its IP. /metrics is
  # plain HTTP without tokens; the health-only probe listener is what the native gRPC probes use
  # (they can do neither TLS nor tokens).
  LANET_ADDR: "0.0.0.0:50051"
  LANET_METRICS_ADDR: "0.0.0.0:9090"
  LANET_PROBE_ADDR: "0.0.0.0:50052"
  # TLS from the Secret lanet-tls and bearer tokens from the Secret lanet-auth, both mounted by
  # deployment.yaml (README, "Security", creates them). For mutual TLS add the clients' CA to lanet-tls
  # as ca.crt and set LANET_TLS_CLIENT_CA: "/etc/lanet/tls/ca.crt".
  LANET_TLS_CERT: "/etc/lanet/tls/tls.crt"
  LANET_TLS_KEY: "/etc/lanet/tls/tls.key"
  LANET_AUTH_TOKEN_FILE: "/etc/lanet/auth/tokens"
  LANET_MAX_CONNECTIONS: "1024"
  LANET_IDLE_TIMEOUT: "120s"
  LANET_MAX_BATCH_SCENES: "4"
  LANET_MAX_BATCH_AGENTS: "512"
  LANET_MAX_WAIT: "1ms"
  LANET_QUEUE_CAPACITY: "256"
  LANET_MAX_CONCURRENT_REQUESTS: "512"
  LANET_REQUEST_TIMEOUT: "30s"
  # deployment.yaml's terminationGracePeriodSeconds (45) = preStop 5 + this 30 + 10 margin: change together.
  LANET_DRAIN_TIMEOUT: "30s"
  # The preStop hook's 5 s sleep already lets endpoints drop the pod before SIGTERM: no second grace.
  LANET_DRAIN_GRACE: "0s"
  LANET_LOG_FORMAT: "json"
  RUST_LOG: "info"
  # Model workers × threads per worker = the CPU the pod gets (resources in deployment.yaml): one
  # single-threaded worker per core.
  LANET_WORKERS: "2"
  LANET_THREADS: "1"
