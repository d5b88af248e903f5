"""The simulated cell: numpy physics for pile, rope and cloth, fake camera and robot."""
