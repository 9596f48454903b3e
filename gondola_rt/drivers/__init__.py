"""Real-cell device drivers (UR5 via ur_rtde, OnRobot RG6 via Modbus TCP, RealSense D435 via pyrealsense2); each imports its library lazily."""
