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
    precision: fp32         # fp32 | fp16 (CUDA) | bf16
