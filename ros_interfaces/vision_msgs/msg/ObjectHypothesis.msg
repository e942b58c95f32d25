# One class hypothesis: a class identifier (e.g. a label or a database key) and its score.
string class_id
float64 score
