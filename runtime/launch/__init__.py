"""`ugv launch FILE`: start the router and every process of a launch file, supervise, stop cleanly."""
