"""Twin time: step times are sums of floating-point steps, so times in seconds compare
within TIME_TOLERANCE_S (the smallest step a scenario may have is 1e-4 s)."""

TIME_TOLERANCE_S = 1e-6
