"""Wire protocol of the fleet: key expressions, message types, codec and link emulation."""
