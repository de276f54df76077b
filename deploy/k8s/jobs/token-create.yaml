# One-shot: creates an API token for a tenant in the job store and prints it, once, to this Job's log.
# `kubectl exec deploy/nbvh-server -- nbvh-server token create ...` is better where exec is allowed: the token
# then goes to your terminal only, not to the pod log (and whatever ships pod logs). docs/deploy.md, "API tokens".
#
#   edit the tenant below, then:  kubectl create -k deploy/k8s/jobs
#   kubectl -n nbvh logs job/nbvh-token-create        (within ttlSecondsAfterFinished)
apiVersion: batch/v1
kind: Job
metadata:
  name: nbvh-token-create
  labels:
    app.kubernetes.io/name: nbvh
    app.kubernetes.io/component: token-create
spec:
  # Never retried: a retry after a lost reply would create a second token for the tenant.
  backoffLimit: 0
  # The Job, its pod and the log holding the secret are deleted 15 minutes after it finished.
  ttlSecondsAfterFinished: 900
  template:
    metadata:
      labels:
        app.kubernetes.io/name: nbvh
        app.kubernetes.io/component: token-create
    spec:
      restartPolicy: Never
      serviceAccountName: nbvh
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: token-create
          image: nbvh-server:0.1.0
          # TENANT: replace "studio-a" with the tenant this token belongs to.
          args: ["nbvh-server", "token", "create", "--tenant", "studio-a", "--description", "created by Job nbvh-token-create", "--quiet"]
          env:
            - name: NBVH_SERVER_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: nbvh-database
                  key: url
            - name: NBVH_SERVER_DATA_DIR
              value: /data
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 1Gi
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
        - name: data
          emptyDir:
            sizeLimit: 100Mi
        - name: tmp
          emptyDir:
            sizeLimit: 100Mi
