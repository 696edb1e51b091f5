# One entry of a class map: numeric class id and its human-readable name.
uint16 class_id
string class_name
