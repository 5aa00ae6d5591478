"""agent_node"""
