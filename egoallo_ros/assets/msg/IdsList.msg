# A list of the IDs of the currently tracked faces, bodies, voices or persons.
std_msgs/Header header
string[] ids
