# wg-perception/object_recognition_msgs ros2 branch: ObjectType.msg - fields only, upstream comments left out
string key
string db
