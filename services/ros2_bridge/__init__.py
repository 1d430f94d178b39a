"""vdse stage ros2_bridge: ROS 2 messages over Zenoh, on the key convention of zenoh-bridge-ros2dds.

Pure cores in core.py (vdse message -> CDR payload, ROS payloads -> vdse sensors fields), the messages and
their layout in messages.py, the Zenoh process wrapper in service.py. Needs ``pip install -e '.[ros2]'``."""
