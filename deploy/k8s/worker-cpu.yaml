# CPU workers: `nbvh-worker serve --queues cpu`, one job at a time per pod, for jobs that ask for no GPU
# (and the default queue, NBVH_SERVER_DEFAULT_QUEUE). KEDA sizes them from the "cpu" queue's length.
# Like the GPU workers they hold no database or S3 credentials.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: nbvh-worker-cpu
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: worker-cpu
spec:
  # No `replicas`: KEDA's ScaledObject below owns the count.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: worker-cpu
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 25%
  template:
    metadata:
      labels:
        app.kubernetes.io/name: nbvh
        app.kubernetes.io/component: worker-cpu
      annotations:
        # Do not let the cluster autoscaler evict a running job to pack nodes.
        cluster-autoscaler.kubernetes.io/safe-to-evict: "false"
    spec:
      serviceAccountName: nbvh
      automountServiceAccountToken: false
      # SIGTERM: the current job finishes, then the worker exits. Killed after this long, the job is
      # dispatched again by the server once its heartbeat stops (counted against max_attempts).
      terminationGracePeriodSeconds: 3600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: nbvh-worker:0.1.0-cpu
          args: ["nbvh-worker", "serve", "--queues", "cpu"]
          env:
            - name: NBVH_WORKER_BROKER_URL
              valueFrom:
                secretKeyRef:
                  name: nbvh-broker
                  key: url
            # As many training threads as the CPUs requested: the job never competes with itself.
            - name: NBVH_WORKER_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: requests.cpu
                  divisor: "1"
            - name: NBVH_WORKER_SCRATCH_DIR
              value: /scratch
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
              ephemeral-storage: 10Gi
            limits:
              memory: 16Gi
              ephemeral-storage: 60Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scratch
              mountPath: /scratch
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: scratch
          emptyDir:
            sizeLimit: 50Gi
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: nbvh-worker-cpu
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: worker-cpu
spec:
  # One at a time during drains; maxUnavailable never blocks a drain at zero or one replica.
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: worker-cpu
  unhealthyPodEvictionPolicy: AlwaysAllow
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: nbvh-worker-cpu
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: worker-cpu
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: nbvh-worker-cpu
  pollingInterval: 15
  # One CPU worker stays up: the default queue is "cpu", and small jobs then start without a pod start.
  minReplicaCount: 1
  maxReplicaCount: 16
  cooldownPeriod: 600
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleUp:
          stabilizationWindowSeconds: 0
          policies:
            - type: Pods
              value: 8
              periodSeconds: 60
        # Waiting jobs are counted, running ones are not: shrink slowly, busy pods finish first.
        scaleDown:
          stabilizationWindowSeconds: 600
          policies:
            - type: Pods
              value: 2
              periodSeconds: 300
  triggers:
    - type: redis
      authenticationRef:
        name: nbvh-redis
      metadata:
        listName: cpu
        listLength: "1"
        activationListLength: "0"
        databaseIndex: "0"
