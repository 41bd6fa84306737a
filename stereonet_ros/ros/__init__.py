"""The rclpy adapters (the only importers of rclpy): the node (``node``), the bag player
(``play``) and the client that publishes pairs to a node and records its outputs (``client``, used
by the demo and the node benchmark). They may import every layer below: ``bag``, ``pipeline``,
``core`` and ``data``."""
