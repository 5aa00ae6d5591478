"""world_server"""
