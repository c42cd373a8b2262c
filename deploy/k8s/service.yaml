apiVersion: v1
kind: Service
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: ssp-serve
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
