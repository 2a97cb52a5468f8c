# GPUs for the learners (NVIDIA Container Toolkit on the host): one GPU each, CUDA device.
#   docker-compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up
# The learner image carries the CUDA wheel's libraries; the host provides the driver.
version: "3.9"

x-gpu: &gpu
  environment:
    SKYSEP_DEVICE: cuda
  deploy:
    resources:
      reservations:
        devices:
          - {driver: nvidia, count: 1, capabilities: [gpu]}

services:
  learner-a: *gpu
  learner-b: *gpu
  learner-b2: *gpu
