# stwam-server replicas: one GPU each. Sessions live in a replica's memory, so clients reach the
# replicas only through the front proxy (front-proxy.yaml), which hashes on the x-stwam-session
# affinity key (see proto/stwam/v1/policy.proto). Apply: kubectl apply -f deploy/k8s/
#
# Model: a model directory (config.json, model.safetensors, dino/vae/umt5 weights, ...) on the
# PersistentVolumeClaim `stwam-models` under /models/<name>. Replace the claim with whatever your
# cluster uses (a read-only NFS/CSI volume, an init container that downloads, a baked image).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: stwam-server
  namespace: stwam
  labels:
    app.kubernetes.io/name: stwam-server
    app.kubernetes.io/part-of: stwam-serve
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: stwam-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: stwam-server
        app.kubernetes.io/part-of: stwam-serve
    spec:
      # Longer than --drain_timeout_s, so a draining replica finishes its queued queries.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: stwam-server
          image: stwam-serve:cuda  # Built from docker/Dockerfile.cuda; push it to your registry.
          imagePullPolicy: IfNotPresent
          args:
            - --model_dir=/models/stwam
            - --device=cuda
            - --dtype=bfloat16
            - --listen=0.0.0.0:50051
            - --metrics_listen=0.0.0.0:9090
            - --max_batch_size=8
            - --max_queue_delay_ms=5
            - --max_sessions=256
            - --session_idle_timeout_s=300
            - --drain_timeout_s=30
            - --log_format=json
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9090
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          # Health is NOT_SERVING from listen until the model is loaded and warmed up (minutes for
          # the paper-size model), and again while draining. The startup probe gives loading up to
          # 15 minutes; readiness takes the pod out of the Services while it is not SERVING.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 90
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # Liveness: restart only a server that no longer answers health RPCs at all; NOT_SERVING
          # (draining) is no reason to restart it. stwam-health --accept_not_serving checks that.
          livenessProbe:
            exec:
              command: ["/opt/stwam/bin/stwam-health", "--target=127.0.0.1:50051", "--timeout_ms=3000",
                        "--accept_not_serving", "--quiet"]
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: models
          persistentVolumeClaim:
            claimName: stwam-models
            readOnly: true
        - name: tmp
          emptyDir: {}
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
---
# Headless: DNS returns one A record per READY pod; the Envoy front proxy resolves it (STRICT_DNS)
# and builds its consistent-hash ring from these addresses.
apiVersion: v1
kind: Service
metadata:
  name: stwam-server-headless
  namespace: stwam
  labels:
    app.kubernetes.io/name: stwam-server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: stwam-server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
---
# Headless, ready or not: Prometheus' DNS discovery scrapes every replica, also one that is loading
# or stuck (deploy/prometheus/prometheus-k8s.yml).
apiVersion: v1
kind: Service
metadata:
  name: stwam-server-metrics
  namespace: stwam
  labels:
    app.kubernetes.io/name: stwam-server
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: stwam-server
  ports:
    - name: metrics
      port: 9090
      targetPort: metrics
---
# Keep at least one replica through voluntary disruptions (node drains).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: stwam-server
  namespace: stwam
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: stwam-server
