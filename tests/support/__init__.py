"""What the tests share: real writers of recordings and datasets (ROS bags, MCAP, Foxglove,
LIBERO HDF5, LeRobot), the drawn rigs and their truth, tiny models, server helpers."""
