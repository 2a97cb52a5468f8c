# Applied to every learner StatefulSet: a GPU, the CUDA device, GPU nodes only.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: any-learner
spec:
  template:
    spec:
      nodeSelector: {nvidia.com/gpu.present: "true"}
      tolerations: [{key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}]
      containers:
        - name: learner
          env:
            - {name: SKYSEP_DEVICE, value: cuda}
          resources:
            limits: {nvidia.com/gpu: 1}
