"""``python -m stereonet_ros.training.train`` (and torchrun's ``-m``): `stereonet_train`."""

import sys

from stereonet_ros.training.train.main import main

sys.exit(main())
