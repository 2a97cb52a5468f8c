# An example: more actors while their CPU is busy. Learners are the bound past a few actors
# per learner (docs/deploy.md#sizing); maxReplicas is where this deployment's sizing put it.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: actor
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: actor}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 80}
