# prometheus-operator scrape of every pod behind the Service (job="ssp-serve", with namespace
# and pod labels, as deploy/prometheus/rules and the adapter rule expect).
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
spec:
  jobLabel: app.kubernetes.io/name
  selector:
    matchLabels:
      app.kubernetes.io/name: ssp-serve
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
