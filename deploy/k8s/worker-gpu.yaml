# GPU workers: `nbvh-worker serve --queues gpu`, one job at a time per pod, one GPU per pod. KEDA sizes the
# Deployment from the length of the "gpu" queue (a Redis list), down to zero when nothing waits.
# Workers hold no database or S3 credentials: each task brings presigned URLs for its asset and results.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: nbvh-worker-gpu
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: worker-gpu
spec:
  # No `replicas`: KEDA's ScaledObject below owns the count.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: worker-gpu
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # No surge: a cluster rarely has a spare GPU for an extra pod. Old pods finish their job before leaving.
      maxSurge: 0
      maxUnavailable: 25%
  template:
    metadata:
      labels:
        app.kubernetes.io/name: nbvh
        app.kubernetes.io/component: worker-gpu
      annotations:
        # The cluster autoscaler must not evict a training job to pack nodes; nodes free up when KEDA scales
        # the workers in.
        cluster-autoscaler.kubernetes.io/safe-to-evict: "false"
    spec:
      serviceAccountName: nbvh
      automountServiceAccountToken: false
      # SIGTERM starts a warm shutdown: the current job runs to its end, then the worker exits. A job still
      # running after this long is killed; the server sees its heartbeat stop and dispatches it again
      # (counted against max_attempts). Raise it towards NBVH_SERVER_JOB_TIMEOUT_S for long jobs.
      terminationGracePeriodSeconds: 3600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # GPU nodes: the label of NVIDIA GPU feature discovery (GPU operator) and the taint most GPU node pools
      # carry. Adjust both to your cluster's (docs/deploy.md, "GPU nodes").
      nodeSelector:
        nvidia.com/gpu.present: "true"
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: worker
          image: nbvh-worker:0.1.0-gpu
          # `args`, not `command`: the image's entrypoint (tini) stays PID 1 and forwards SIGTERM.
          args: ["nbvh-worker", "serve", "--queues", "gpu"]
          env:
            - name: NBVH_WORKER_BROKER_URL
              valueFrom:
                secretKeyRef:
                  name: nbvh-broker
                  key: url
            # As many training threads as the CPUs this pod was given.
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
              cpu: "8"
              memory: 32Gi
              ephemeral-storage: 10Gi
              nvidia.com/gpu: 1
            limits:
              memory: 48Gi
              ephemeral-storage: 60Gi
              nvidia.com/gpu: 1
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
            - name: dshm
              mountPath: /dev/shm
      volumes:
        # The unpacked asset, its BVH and the bundle being built; emptied after each job.
        - name: scratch
          emptyDir:
            sizeLimit: 50Gi
        - name: tmp
          emptyDir:
            sizeLimit: 2Gi
        # PyTorch shares tensors through /dev/shm; the container default is 64 MiB.
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 4Gi
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: nbvh-worker-gpu
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: worker-gpu
spec:
  # A drain evicts one GPU worker at a time (each then finishes its job within the grace period). A
  # maxUnavailable budget, unlike minAvailable, never blocks a drain when KEDA has scaled to zero or one.
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: nbvh
      app.kubernetes.io/component: worker-gpu
  unhealthyPodEvictionPolicy: AlwaysAllow
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: nbvh-worker-gpu
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: worker-gpu
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: nbvh-worker-gpu
  pollingInterval: 15
  # Zero GPU pods when the queue has been empty this long.
  minReplicaCount: 0
  maxReplicaCount: 4
  cooldownPeriod: 900
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleUp:
          stabilizationWindowSeconds: 0
          policies:
            - type: Pods
              value: 4
              periodSeconds: 60
        # The queue length counts waiting jobs, not running ones: when it drops, the HPA removes pods that
        # may be busy (they finish first, see terminationGracePeriodSeconds). Shrinking slowly keeps that rare.
        scaleDown:
          stabilizationWindowSeconds: 900
          policies:
            - type: Pods
              value: 1
              periodSeconds: 300
  triggers:
    - type: redis
      authenticationRef:
        name: nbvh-redis
      metadata:
        # Celery's Redis transport keeps each queue as a list named after it.
        listName: gpu
        # One waiting job per worker: a worker runs one job at a time (prefetch 1).
        listLength: "1"
        activationListLength: "0"
        # The database of the broker URL (redis://...:6379/0).
        databaseIndex: "0"
