# stereonet_node parameters. Use with:
#   ros2 run stereonet_ros stereonet_node --ros-args --params-file config/stereonet.yaml
# "/**" matches the node under any name or namespace.
/**:
  ros__parameters:
    k: 3                    # downsampling convolutions: 3 (1/8 cost volume) or 4 (1/16)
    refinement_levels: 3    # 0..k; k = the paper's "multi", 1 = "single"
    max_disparity: 192      # search range D in pixels
    weights: ""             # "" = the shipped checkpoint for (k, refinement_levels); or a path
    device: auto            # auto | cpu | cuda | cuda:N
    precision: auto         # auto (bf16 on CPUs with native bf16, fp16 on CUDA) | fp32 | fp16 | bf16
    compile: true           # torch.compile for the camera's size; the first frame waits ~10-40 s on a CPU
