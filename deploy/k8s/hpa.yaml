# Scale on the mean number of requests waiting per pod (ssp_queue_depth, summed over the pod's
# workers, averaged over 1 min), served to the HPA by prometheus-adapter (see
# prometheus-adapter-rules.yaml); CPU as a backstop. How the target was chosen:
# docs/operations.md, "Autoscaling".
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: ssp-serve
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric:
          name: ssp_queue_depth_avg1m
        target:
          type: AverageValue
          averageValue: "4"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 80
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
        - type: Pods
          value: 2
          periodSeconds: 30
      selectPolicy: Max
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 25
          periodSeconds: 60
