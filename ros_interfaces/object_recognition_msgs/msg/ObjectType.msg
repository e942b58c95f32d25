# The type of a recognised object: its unique identifier in a database of known objects, and that
# database's parameters (a JSON or YAML string, free format).

string type

string db
