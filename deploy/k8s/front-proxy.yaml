# Front proxy: Envoy in front of the stwam-server replicas, consistent hashing (ring hash) on the
# `x-stwam-session` request header, i.e. the client-chosen affinity key that the client library
# sends on CreateSession and every later call of a session (proto/stwam/v1/policy.proto). Every
# Envoy replica builds the same ring from the same set of server addresses, so any number of proxy
# replicas agree on where a session lives. Calls without the header (GetPolicyInfo, health) go to
# any replica.
#
# Endpoints: STRICT_DNS on the headless Service re-resolves every 5 s (ready pods only), and an
# active grpc.health.v1 check drops a replica that reports NOT_SERVING (loading or draining) from
# the ring at once. Adding or removing a replica moves only the keys of about 1/N of the sessions;
# those sessions get NOT_FOUND and the client opens a new session with a new key.
apiVersion: v1
kind: ConfigMap
metadata:
  name: stwam-proxy
  namespace: stwam
data:
  envoy.yaml: |
    admin:
      address:
        socket_address: {address: 0.0.0.0, port_value: 9901}
    static_resources:
      listeners:
        - name: grpc
          address:
            socket_address: {address: 0.0.0.0, port_value: 8080}
          filter_chains:
            - filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: stwam
                    codec_type: AUTO
                    # StreamSession streams live as long as an episode.
                    stream_idle_timeout: 3600s
                    http2_protocol_options:
                      max_concurrent_streams: 1024
                    route_config:
                      name: stwam
                      virtual_hosts:
                        - name: stwam
                          domains: ["*"]
                          routes:
                            - match: {prefix: "/"}
                              route:
                                cluster: stwam-server
                                timeout: 0s  # No route timeout: clients set gRPC deadlines.
                                hash_policy:
                                  - header: {header_name: x-stwam-session}
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
      clusters:
        - name: stwam-server
          type: STRICT_DNS
          dns_lookup_family: V4_ONLY
          dns_refresh_rate: 5s
          respect_dns_ttl: false
          lb_policy: RING_HASH
          ring_hash_lb_config:
            minimum_ring_size: 1024
          connect_timeout: 2s
          typed_extension_protocol_options:
            envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
              "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
              explicit_http_config:
                http2_protocol_options:
                  max_concurrent_streams: 1024
          health_checks:
            - timeout: 2s
              interval: 5s
              unhealthy_threshold: 2
              healthy_threshold: 1
              grpc_health_check: {}
          load_assignment:
            cluster_name: stwam-server
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address:
                          address: stwam-server-headless.stwam.svc.cluster.local
                          port_value: 50051
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: stwam-proxy
  namespace: stwam
  labels:
    app.kubernetes.io/name: stwam-proxy
    app.kubernetes.io/part-of: stwam-serve
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: stwam-proxy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: stwam-proxy
        app.kubernetes.io/part-of: stwam-serve
      annotations:
        # Roll the proxies when the configuration changes (update by hand or with your tooling).
        stwam-serve/config-version: "1"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 101
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.31-latest
          args: ["-c", "/etc/envoy/envoy.yaml", "--log-level", "warn", "--disable-hot-restart"]
          ports:
            - name: grpc
              containerPort: 8080
            - name: admin
              containerPort: 9901
          readinessProbe:
            httpGet:
              path: /ready
              port: admin
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: grpc
            periodSeconds: 20
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: stwam-proxy
---
# The address clients use (gRPC, plaintext h2c; terminate TLS here or in front, or run the servers
# with --tls_cert/--tls_key and switch the cluster to a TLS transport socket).
apiVersion: v1
kind: Service
metadata:
  name: stwam
  namespace: stwam
  labels:
    app.kubernetes.io/name: stwam-proxy
spec:
  type: LoadBalancer
  selector:
    app.kubernetes.io/name: stwam-proxy
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
---
# Headless, for Prometheus' DNS discovery of the proxies' admin /stats/prometheus.
apiVersion: v1
kind: Service
metadata:
  name: stwam-proxy-admin
  namespace: stwam
  labels:
    app.kubernetes.io/name: stwam-proxy
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: stwam-proxy
  ports:
    - name: admin
      port: 9901
      targetPort: admin
