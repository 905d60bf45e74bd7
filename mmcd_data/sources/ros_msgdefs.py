"""ROS 2 message definitions (.msg text) of the types a carla-ros-bridge recording carries, and
the concatenated form ROS 2 MCAP schemas use (the top-level definition, then every dependency
after a line of 80 '=' and a `MSG: pkg/Type` line, as rosbag2 writes them).

Field lists follow the ROS 2 (Humble) interfaces: builtin_interfaces, std_msgs, geometry_msgs,
sensor_msgs, nav_msgs, tf2_msgs, shape_msgs, carla_msgs from carla-simulator/ros-carla-msgs (the
CarlaEgoVehicle* types of the ROS 2 bridge releases), and derived_object_msgs from
astuff/astuff_sensor_msgs (4.0, the ROS 2 release; the bridge's `/carla/objects`). Foxy's
shape_msgs/SolidPrimitive has no PRISM and no `polygon`; the adapter decodes with the schema a bag
embeds, so either reads. Comments are trimmed; fields, types,
constants and defaults are as upstream. The adapter documents which fields it reads; the tests
write bags with these definitions.
"""

from __future__ import annotations

import re

SEPARATOR = "=" * 80

MSG_DEFS: dict[str, str] = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec\n",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/String": "string data\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/Point32": "float32 x\nfloat32 y\nfloat32 z\n",
    "geometry_msgs/Polygon": "Point32[] points\n",
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/PoseWithCovariance": "Pose pose\nfloat64[36] covariance\n",
    "geometry_msgs/Twist": "Vector3 linear\nVector3 angular\n",
    "geometry_msgs/TwistWithCovariance": "Twist twist\nfloat64[36] covariance\n",
    "geometry_msgs/Accel": "Vector3 linear\nVector3 angular\n",
    "geometry_msgs/Transform": "Vector3 translation\nQuaternion rotation\n",
    "geometry_msgs/TransformStamped": (
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n"
    ),
    "tf2_msgs/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
    "nav_msgs/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n"
    ),
    "sensor_msgs/Image": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n"
    ),
    "sensor_msgs/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n",
    "sensor_msgs/RegionOfInterest": (
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n"
    ),
    "sensor_msgs/CameraInfo": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nRegionOfInterest roi\n"
    ),
    "sensor_msgs/PointField": (
        "uint8 INT8    = 1\nuint8 UINT8   = 2\nuint8 INT16   = 3\nuint8 UINT16  = 4\n"
        "uint8 INT32   = 5\nuint8 UINT32  = 6\nuint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\n"
        "string name\nuint32 offset\nuint8 datatype\nuint32 count\n"
    ),
    "sensor_msgs/PointCloud2": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n"
        "bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n"
    ),
    "shape_msgs/SolidPrimitive": (
        "uint8 BOX=1\nuint8 SPHERE=2\nuint8 CYLINDER=3\nuint8 CONE=4\nuint8 PRISM=5\n"
        "uint8 type\nfloat64[<=3] dimensions\n"
        "uint8 BOX_X=0\nuint8 BOX_Y=1\nuint8 BOX_Z=2\nuint8 SPHERE_RADIUS=0\n"
        "uint8 CYLINDER_HEIGHT=0\nuint8 CYLINDER_RADIUS=1\nuint8 CONE_HEIGHT=0\n"
        "uint8 CONE_RADIUS=1\nuint8 PRISM_HEIGHT=0\ngeometry_msgs/Polygon polygon\n"
    ),
    "derived_object_msgs/Object": (
        "std_msgs/Header header\nuint32 id\nuint8 detection_level\n"
        "uint8 OBJECT_DETECTED=0\nuint8 OBJECT_TRACKED=1\nbool object_classified\n"
        "geometry_msgs/Pose pose\ngeometry_msgs/Twist twist\ngeometry_msgs/Accel accel\n"
        "geometry_msgs/Polygon polygon\nshape_msgs/SolidPrimitive shape\nuint8 classification\n"
        "uint8 CLASSIFICATION_UNKNOWN=0\nuint8 CLASSIFICATION_UNKNOWN_SMALL=1\n"
        "uint8 CLASSIFICATION_UNKNOWN_MEDIUM=2\nuint8 CLASSIFICATION_UNKNOWN_BIG=3\n"
        "uint8 CLASSIFICATION_PEDESTRIAN=4\nuint8 CLASSIFICATION_BIKE=5\n"
        "uint8 CLASSIFICATION_CAR=6\nuint8 CLASSIFICATION_TRUCK=7\n"
        "uint8 CLASSIFICATION_MOTORCYCLE=8\nuint8 CLASSIFICATION_OTHER_VEHICLE=9\n"
        "uint8 CLASSIFICATION_BARRIER=10\nuint8 CLASSIFICATION_SIGN=11\n"
        "uint8 classification_certainty\nuint32 classification_age\n"
    ),
    "derived_object_msgs/ObjectArray": (
        "std_msgs/Header header\nderived_object_msgs/Object[] objects\n"
    ),
    "carla_msgs/CarlaEgoVehicleControl": (
        "std_msgs/Header header\nfloat32 throttle\nfloat32 steer\nfloat32 brake\n"
        "bool hand_brake\nbool reverse\nint32 gear\nbool manual_gear_shift\n"
    ),
    "carla_msgs/CarlaEgoVehicleStatus": (
        "std_msgs/Header header\nfloat32 velocity\ngeometry_msgs/Accel acceleration\n"
        "geometry_msgs/Quaternion orientation\nCarlaEgoVehicleControl control\n"
    ),
}

_PRIMITIVES = {
    "bool",
    "byte",
    "char",
    "float32",
    "float64",
    "int8",
    "uint8",
    "int16",
    "uint16",
    "int32",
    "uint32",
    "int64",
    "uint64",
    "string",
    "wstring",
}


def short_name(type_name: str) -> str:
    """'sensor_msgs/msg/Image' → 'sensor_msgs/Image'."""
    parts = type_name.split("/")
    return f"{parts[0]}/{parts[-1]}"


def _dependencies(name: str) -> list[str]:
    pkg = name.split("/")[0]
    deps = []
    for line in MSG_DEFS[name].splitlines():
        field_type = re.sub(r"\[.*\]$", "", line.split()[0]) if line.strip() else ""
        base = field_type.split("<")[0]
        if not base or base in _PRIMITIVES:
            continue
        deps.append(base if "/" in base else f"{pkg}/{base}")
    return deps


def full_definition(type_name: str) -> str:
    """The ROS 2 MCAP schema text of `type_name` ('pkg/msg/Type' or 'pkg/Type')."""
    top = short_name(type_name)
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in _dependencies(name):
            if dep not in order and dep != top:
                order.append(dep)
                visit(dep)

    visit(top)
    parts = [MSG_DEFS[top].rstrip("\n")]
    parts += [f"{SEPARATOR}\nMSG: {dep}\n{MSG_DEFS[dep].rstrip(chr(10))}" for dep in order]
    return "\n".join(parts) + "\n"


def ros_type(name: str) -> str:
    """'sensor_msgs/Image' → 'sensor_msgs/msg/Image' (the schema name rosbag2 writes)."""
    pkg, msg = short_name(name).split("/")
    return f"{pkg}/msg/{msg}"
