# Metadata of a vision pipeline: method name and where its class database lives.
std_msgs/Header header
string method
string database_location
int32 database_version
