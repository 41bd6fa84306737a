"""`python -m stereonet_ros.tools.bench <what>`: the same as `stereonet_bench <what>`."""

import sys

from stereonet_ros.tools.bench import main

sys.exit(main())
