# nbvh-server: gRPC :50051 and REST :8080 in one process. With a broker it keeps no state of its own (jobs in
# PostgreSQL, blobs in S3, queue and events in Redis), so it runs as several replicas behind one Service.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: nbvh-server
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: server
spec:
  # No `replicas`: the HorizontalPodAutoscaler below owns the count (2..6); a fixed value here would be reset
  # on every `kubectl apply`.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never below the serving count during a rollout.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: nbvh
        app.kubernetes.io/component: server
      annotations:
        # For Prometheus setups that discover targets by annotation (a ServiceMonitor works as well).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: nbvh
      automountServiceAccountToken: false
      # Lets open uploads, downloads and event streams finish after SIGTERM; jobs run on the workers.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        # Replicas on different nodes where possible, so one node going away leaves the API up.
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: nbvh
              app.kubernetes.io/component: server
      containers:
        - name: server
          image: nbvh-server:0.1.0
          # `args`, not `command`: the image's entrypoint (tini) stays PID 1.
          args: ["nbvh-server", "serve", "--host", "0.0.0.0", "--grpc-port", "50051", "--http-port", "8080"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8080
              protocol: TCP
          envFrom:
            - configMapRef:
                name: nbvh-server-config
          env:
            - name: NBVH_SERVER_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: nbvh-database
                  key: url
            - name: NBVH_SERVER_BROKER_URL
              valueFrom:
                secretKeyRef:
                  name: nbvh-broker
                  key: url
            - name: AWS_ACCESS_KEY_ID
              valueFrom:
                secretKeyRef:
                  name: nbvh-s3
                  key: AWS_ACCESS_KEY_ID
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom:
                secretKeyRef:
                  name: nbvh-s3
                  key: AWS_SECRET_ACCESS_KEY
          # The kubelet's native gRPC probes ask grpc.health.v1 on the gRPC port. They speak plaintext only:
          # with TLS in the server (NBVH_SERVER_TLS_CERT) switch them to httpGet /healthz, /readyz with
          # scheme HTTPS on port http (docs/deploy.md, "TLS").
          startupProbe:
            grpc:
              port: 50051
            # Up to 150 s for the first start (schema migrations, connecting to PostgreSQL, S3 and Redis).
            periodSeconds: 5
            failureThreshold: 30
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            grpc:
              port: 50051
              service: nbvh.v1.CompressionService
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # Endpoints drop the pod while it still serves: no new connection is sent to a stopping server.
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
              ephemeral-storage: 2Gi
            limits:
              memory: 4Gi
              ephemeral-storage: 24Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        # Uploads are staged here before they go to S3 (max_upload_bytes is 2 GiB by default, archives
        # are inspected here): node-local scratch, lost with the pod, which is fine.
        - name: data
          emptyDir:
            sizeLimit: 20Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: nbvh-server
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # Plaintext HTTP/2, so gateways and meshes that read appProtocol route it as gRPC.
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: nbvh-server
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: server
spec:
  # Node drains take the replicas one at a time: the API stays up.
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: server
  # A replica that is not Ready may be evicted anyway, so a crash-looping pod cannot block a drain.
  unhealthyPodEvictionPolicy: AlwaysAllow
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: nbvh-server
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: nbvh-server
  # Two at least, so the PodDisruptionBudget above can let one go during a drain.
  minReplicas: 2
  maxReplicas: 6
  metrics:
    # Upload inspection and download streaming are what costs CPU on the server.
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      # Slow to shrink: a replica that goes away cuts its clients' open streams (they resume, but still).
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
