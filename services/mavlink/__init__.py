"""Everything MAVLink on the service side: the rover bridge, one rover's link, mavsim's sockets and verb, lbcs up --plant mavlink."""
