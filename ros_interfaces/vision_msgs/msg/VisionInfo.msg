# Metadata of a vision pipeline: the method used and where its class database lives.
std_msgs/Header header

# Name of the method (e.g. the detector).
string method

# Location of the class database (a file path, a URL, or a parameter name).
string database_location

# Version of that database, incremented when it changes.
int32 database_version
