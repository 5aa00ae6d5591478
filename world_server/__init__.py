"""The world server and its domains: pure, seeded simulations, and the process that runs one over Zenoh."""
