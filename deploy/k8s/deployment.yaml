apiVersion: apps/v1
kind: Deployment
metadata:
  name: lanet
  labels:
    app.kubernetes.io/name: lanet
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: lanet
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never below the current capacity during a rollout.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lanet
      annotations:
        # For a Prometheus that discovers pods by annotation (the common kubernetes-pods job).
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: "/metrics"
    spec:
      # preStop 5 s + LANET_DRAIN_TIMEOUT 30 s + 10 s margin: the kubelet's SIGKILL never cuts the
      # drain short (configmap.yaml).
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: lanet
          image: lanet:0.1.0
          imagePullPolicy: IfNotPresent
          args: []
          envFrom:
            - configMapRef:
                name: lanet-config
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
            - name: probe
              containerPort: 50052
              protocol: TCP
          # Requests = limits (Guaranteed QoS): the forward pass is CPU-bound and latency suffers from
          # throttling; LANET_WORKERS in the ConfigMap matches the CPU count.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          # Native gRPC probes (grpc.health.v1) on the plaintext health-only listener (LANET_PROBE_ADDR:
          # these probes can do neither TLS nor tokens): the server answers NOT_SERVING while loading
          # and while draining, so a draining pod leaves the Service endpoints at once.
          startupProbe:
            grpc:
              port: 50052
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50052
              service: lanet.v1.Predictor
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50052
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Gives endpoint controllers and client-side balancers time to drop this pod before the
            # drain refuses new scenes.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: tls
              mountPath: /etc/lanet/tls
              readOnly: true
            - name: auth
              mountPath: /etc/lanet/auth
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
        # Not optional: a pod without its certificate or tokens does not start (it would otherwise
        # serve in plaintext, or to anyone).
        - name: tls
          secret:
            secretName: lanet-tls
            defaultMode: 0440
        - name: auth
          secret:
            secretName: lanet-auth
            defaultMode: 0440
