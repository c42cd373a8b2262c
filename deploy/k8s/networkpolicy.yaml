# Only pods of the namespaces the kustomization names (its patch of this policy's values) may
# reach the service's port; everything else in the cluster is refused. The kubelet's probes are
# not subject to NetworkPolicy.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: ssp-serve
  policyTypes:
    - Ingress
  ingress:
    - from:
        - namespaceSelector:
            matchExpressions:
              - key: kubernetes.io/metadata.name
                operator: In
                values: [ssp-clients, monitoring]
      ports:
        - port: http
          protocol: TCP
        - port: grpc
          protocol: TCP
