# The PORA server on Kubernetes: N replicas of the image docker/Dockerfile builds, behind Services,
# scaled on CPU. Validated offline against the Kubernetes schemas (tests/docker/test_k8s.py);
# docs/server.md ("Scale-out") says how clients spread their calls over the replicas.
#
#   kubectl apply -f docker/k8s/pora.yaml
#   kubectl create secret generic pora-api-keys --from-literal=keys=KEY1,KEY2   # optional: auth on
#
# Every replica loads the model itself (a few MB) and is independent: no shared state, so any
# replica may answer any request, and a stream stays on the replica it opened on.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pora
  labels: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}  # capacity never drops during a rollout
  template:
    metadata:
      labels: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # drain 5 s (endpoints and load balancers notice NOT_SERVING) + up to 30 s for in-flight requests
      terminationGracePeriodSeconds: 45
      securityContext: {runAsNonRoot: true, seccompProfile: {type: RuntimeDefault}}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
      containers:
        - name: pora
          image: pora:latest
          imagePullPolicy: IfNotPresent
          command: ["pora", "serve", "--host", "0.0.0.0", "--drain-s", "5"]
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
            - {name: grpc, containerPort: 50051, protocol: TCP}
          env:
            # One single-thread server process per CPU of the limit (the layout measured best on a
            # 2-core VM: docs/server.md, "Worker processes"), said explicitly: the node's core count is
            # not the container's quota (the server also reads the cgroup quota when neither is set).
            - name: PORA_PROCESSES
              valueFrom:
                resourceFieldRef: {containerName: pora, resource: limits.cpu, divisor: "1"}
            - {name: PORA_THREADS, value: "1"}
            - name: PORA_API_KEYS
              valueFrom:
                secretKeyRef: {name: pora-api-keys, key: keys, optional: true}  # absent: auth off
            - {name: PORA_LOG_LEVEL, value: info}
          # Measured on a 2-core VM: two processes share the loaded weights (forked after loading); the
          # cgroup counts a shared page once (docs/server.md, "Worker processes": RSS and PSS).
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 1536Mi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          # The model loads and a warm-up request runs before gRPC health says SERVING; until then
          # neither liveness nor readiness is asked.
          startupProbe:
            grpc: {port: 50051, service: pora.v1.PoraService}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6  # a minute of silence: a busy server answers /healthz off the queue
---
# REST and gRPC on one virtual IP. kube-proxy balances connections, not requests: right for REST
# clients that open several connections, but one gRPC channel stays on one replica. gRPC clients
# that want per-call spreading use the headless Service below (or an L7 proxy, or several addresses:
# sim_client's clients take a list).
apiVersion: v1
kind: Service
metadata:
  name: pora
  labels: {app.kubernetes.io/name: pora}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
  ports:
    - {name: http, port: 8000, targetPort: http, protocol: TCP}
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
---
# One DNS record per ready replica, for client-side balancing: grpc `dns:///pora-grpc:50051` with
# the round_robin policy, or the addresses as sim_client's list.
apiVersion: v1
kind: Service
metadata:
  name: pora-grpc
  labels: {app.kubernetes.io/name: pora}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: kubernetes.io/h2c}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pora
  labels: {app.kubernetes.io/name: pora}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: pora}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # Of the CPU request (2 cores). One client alone keeps about one core busy (one single-thread
    # process works on its request, the other waits), so 70 % means "more than one planner's worth
    # of work per replica".
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300  # a replica loads in seconds, but churn costs warm caches
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: pora
  labels: {app.kubernetes.io/name: pora}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pora, app.kubernetes.io/component: server}
