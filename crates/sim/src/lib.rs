//! lelan-sim: procedural worlds, the egocentric renderer, the robot, episodes and scores
//! (DESIGN.md). Not yet filled: the simulator issue builds it.
