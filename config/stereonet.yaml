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
    sync: exact             # exact | approximate: pair left/right by equal stamps or within slop
    slop: 0.01              # approximate sync: largest left/right stamp gap in seconds
    queue_size: 5           # unpaired images kept per side
    qos_reliability: auto   # input QoS: auto (what the publishers offer, as rosbag2 records) | reliable | best_effort
    qos_depth: 5            # input and output QoS history depth
    publish_disparity: true # stereo_msgs/DisparityImage on 'disparity' (changeable at run time)
    publish_depth: true     # 'depth/image' (in depth_encoding) and 'depth/camera_info' (run time)
    depth_encoding: 32FC1   # 32FC1 metres, NaN invalid (REP 118), or 16UC1 millimetres, 0 invalid or beyond 65.535 m (run time)
    publish_confidence: true  # 'confidence' (32FC1, 0..1) (run time)
    min_depth: 0.0          # metres; nearer depth becomes NaN; 0 = no limit (run time)
    max_depth: 0.0          # metres; farther depth becomes NaN; 0 = no limit (run time)
    status_period: 5.0      # seconds between status summaries (log and '~/status')
    publish_points: false   # 'points2' (PointCloud2, organised x, y, z, rgb; NaN invalid) (run time)
    confidence_threshold: 0.0  # confidence below this = invalid in disparity/depth/points; 0 = off (run time)
    image_transport: raw    # raw (Image on left|right/image_rect) | compressed (CompressedImage on .../compressed)
    input_bit_depth: 0      # 16-bit inputs' sensor bits (mono16 from a 12-bit camera: 12); 0 = auto (10/12/14/16 from the values seen)
    rectify: false          # true: inputs are raw (left|right/image_raw + calibrated camera_info), rectified here
    publish_rectified: false  # with rectify: the rectified views on left|right/image_rect (run time)
    guide: sgbm             # sgbm: SGBM's confident pixels kept, the network fills the rest | none: the network alone (run time)
    matcher_scale: 0.0      # the guide's matcher at this fraction of the resolution; 0 = input_scale's (run time)
    input_scale: 1.0        # 0.25..1: run the network at this fraction of the resolution; outputs stay full size (run time)
    inference_threads: 0    # CPU threads of inference; 0 = every core, less adapt_threads while adapting
    # Online adaptation to this camera (node only; the replay and the fleet ignore these):
    adapt: false            # true: adapt while serving, better weights switched in and written to adapt_output (run time)
    adapt_output: ""        # "" = $ROS_HOME/stereonet_ros/<node's full name>_<variant>.pt (~/.ros without ROS_HOME)
    adapt_frames: 24        # frames kept, spread over time and views; one in four held back to judge
    adapt_threads: 1        # CPU threads of the adaptation worker (lower priority than inference)
    adapt_precision: auto   # the worker's training precision: auto (bf16 where native, else fp32) | fp32 | bf16
    adapt_batch_size: 2     # crops a worker step (two cost about what one does on a CPU)
    adapt_evaluate_every: 50  # steps between held-back evaluations (each may hand better weights back)
    adapt_minutes: 0.0      # budget from each 'adapt: true' (0 = until set false); then the cores go back
    adapt_patience: 20      # evaluations without a 2 % gain before the worker ends as converged (0 = never)
    adapt_switch_period: 60.0  # least seconds between two switches to adapted weights
