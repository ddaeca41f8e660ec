# Scales on CPU: the forward pass is CPU-bound, so utilisation tracks load, and it needs no metrics
# adapter. With prometheus-adapter, lanet_queue_depth (a Pods metric) is the direct saturation
# signal (README, "Scaling out").
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lanet
  labels:
    app.kubernetes.io/name: lanet
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: lanet
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # Long-lived gRPC connections rebalance slowly: do not flap.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
