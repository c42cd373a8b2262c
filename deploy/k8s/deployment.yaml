# ssp-serve on Kubernetes (docs/operations.md): the Dockerfile's image, 2 worker processes x 1
# torch thread on 2 CPUs (the threading rule), read-only root filesystem, metrics added up
# across the workers in an emptyDir.
#   make image (or docker build -t ssp-serve:0.1.0 .) && kubectl apply -k deploy/k8s
# `make image-test` runs that image with this container's user, probes, read-only root
# filesystem, emptyDirs and environment (docs/operations.md, "The image").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ssp-serve
  labels:
    app.kubernetes.io/name: ssp-serve
    app.kubernetes.io/component: api
spec:
  replicas: 2  # the HPA owns this once applied (minReplicas 2)
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: ssp-serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ssp-serve
        app.kubernetes.io/component: api
    spec:
      # > preStop (5 s) + the longest a request may run (SSP_REQUEST_TIMEOUT_S, 20 s) + the
      # model registry's close; tests/test_deploy.py checks the margin.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's user ssp
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: ssp-serve
      containers:
        - name: ssp-serve
          image: ssp-serve:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 8001
              protocol: TCP
          env:
            - name: HOST
              value: "0.0.0.0"
            - name: PORT
              value: "8000"
            - name: SSP_GRPC_PORT
              value: "8001"
            # Threading rule (docs/operations.md): workers x torch threads = CPU limit, one
            # torch thread per worker.
            - name: SSP_WORKERS
              value: "2"
            - name: SSP_TORCH_THREADS
              value: "1"
            - name: OMP_NUM_THREADS
              value: "1"
            - name: SSP_REQUEST_TIMEOUT_S
              value: "20"
            - name: PROMETHEUS_MULTIPROC_DIR
              value: /run/ssp-metrics
            - name: SSP_ACCESS_LOG
              value: "false"
            # API keys from the Secret ssp-serve-api-keys (kustomization.yaml: api-keys.txt);
            # an in-place update of the Secret is picked up without a restart
            # (docs/operations.md, "API keys"). Reloading models over HTTP stays off.
            - name: SSP_API_KEYS_FILE
              value: /etc/ssp-serve/keys/api-keys.txt
            - name: SSP_ALLOW_RELOAD
              value: "false"
          resources:
            requests:
              cpu: "2"
              memory: 1536Mi
            limits:
              cpu: "2"
              memory: 2Gi
          # Loading and warming up the models: /readyz answers 503 until done (up to 2 min).
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            # the standard gRPC health service (grpc.health.v1.Health/Check, SERVING as
            # /readyz is 200): ready means both protocols answer
            grpc:
              port: 8001
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              # Keep serving while the endpoint is removed from the Service, then SIGTERM.
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: metrics
              mountPath: /run/ssp-metrics
            - name: api-keys
              mountPath: /etc/ssp-serve/keys
              readOnly: true
      volumes:
        - name: api-keys
          secret:
            secretName: ssp-serve-api-keys
            defaultMode: 0440
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: metrics
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
