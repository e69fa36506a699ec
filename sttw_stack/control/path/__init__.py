"""Where on the floor a drift lies: the outer loop that places the drift circle in the world."""
