# balltraj-server on Kubernetes: a Deployment of identical replicas behind one Service.
#
# Each court (vision system) holds one long-lived Track stream, i.e. one HTTP/2 connection; a plain
# L4 Service balances connections, so a court's stream stays on the replica it reached (its
# affinity) and no session state needs sharing. See deploy/README.md.
#
# The image is expected to carry the binary at /usr/local/bin/balltraj-server and the model
# registry (this repository's models/ folder) at /srv/balltraj/models.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: balltraj-server
  labels: { app.kubernetes.io/name: balltraj-server }
spec:
  replicas: 3
  selector:
    matchLabels: { app.kubernetes.io/name: balltraj-server }
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 0, maxSurge: 1 }
  template:
    metadata:
      labels: { app.kubernetes.io/name: balltraj-server }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # Longer than --shutdown-grace, so the server drains and exits on its own before SIGKILL.
      terminationGracePeriodSeconds: 30
      containers:
        - name: balltraj-server
          image: ghcr.io/balltraj/balltraj-server:0.1.0
          args: ["serve"]
          env:
            - { name: BALLTRAJ_REGISTRY, value: /srv/balltraj/models }
            - { name: BALLTRAJ_LISTEN, value: "0.0.0.0:50051" }
            - { name: BALLTRAJ_METRICS_LISTEN, value: "0.0.0.0:9464" }
            - { name: BALLTRAJ_LOG_FORMAT, value: json }
            - { name: BALLTRAJ_SESSION_IDLE, value: 10s }
            - { name: BALLTRAJ_SHUTDOWN_GRACE, value: 20s }
            - { name: BALLTRAJ_MAX_STREAMS, value: "1024" }
            # Memory: an open trajectory holds about 80-180 KiB, up to 0.6 MiB at the default
            # 4096-point limit (cargo bench -p balltraj-server --bench session_memory); 1536 of them
            # fit the 1 GiB limit below even at worst (about 0.9 GiB), and typically take 0.3 GiB.
            - { name: BALLTRAJ_MAX_SESSIONS, value: "1536" }
            - { name: RUST_LOG, value: info }
          ports:
            - { name: grpc, containerPort: 50051, protocol: TCP }
            - { name: metrics, containerPort: 9464, protocol: TCP }
          # gRPC health (grpc.health.v1): SERVING once the registry has loaded, NOT_SERVING while
          # draining, so a draining pod leaves the Service before its streams are ended.
          startupProbe:
            grpc: { port: 50051, service: balltraj.v1.Predictor }
            periodSeconds: 1
            failureThreshold: 60
          readinessProbe:
            grpc: { port: 50051, service: balltraj.v1.Predictor }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50051 }
            periodSeconds: 10
            failureThreshold: 3
          resources:
            # The per-point work is CPU-bound and takes microseconds; two cores serve the benchmark
            # target of 50 courts at 220 points per second with room to spare.
            requests: { cpu: "2", memory: 256Mi }
            limits: { memory: 1Gi }
          securityContext:
            runAsNonRoot: true
            runAsUser: 65532
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
---
apiVersion: v1
kind: Service
metadata:
  name: balltraj
  labels: { app.kubernetes.io/name: balltraj-server }
spec:
  selector: { app.kubernetes.io/name: balltraj-server }
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: balltraj-server
spec:
  minAvailable: 2
  selector:
    matchLabels: { app.kubernetes.io/name: balltraj-server }
