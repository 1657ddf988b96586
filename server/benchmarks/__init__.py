"""The measurements of `rcm-console bench` beyond `server.bench`: the robot link's round
trip and the throughput of a sweep."""
