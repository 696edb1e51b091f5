# A 2-D point in image coordinates (pixels; x right, y down).
float64 x
float64 y
