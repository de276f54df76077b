# How KEDA reaches the broker's Redis to read the queue lengths (parameters of its redis scaler).
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: nbvh-redis
spec:
  secretTargetRef:
    - parameter: address
      name: nbvh-broker
      key: redis-address
    - parameter: password
      name: nbvh-broker
      key: redis-password
