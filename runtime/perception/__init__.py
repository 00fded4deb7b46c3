"""The lidar detection bridge (issue 6): 3-D detections or point clouds in, the planar target in Sigma_T out.

Pure cores, no I/O (docs/perception.md):
- `transform`: the sensor's extrinsic on the turntable; projection onto the turntable plane.
- `cloud`: the point-cloud frame on the bus (`sensor/points`), N x 3 / N x 4 float32.
- `pointcloud2`: ROS 2 sensor_msgs/PointCloud2 in CDR, as zenoh-bridge-ros2dds carries it.
- `detector`: height band, voxel clustering, target-like clusters (a cloud -> candidates).
- `target`: candidate selection and gating against the tracker's prediction, explicit loss.
- `detections`: an external detector's 3-D objects -> candidates.
"""
