"""robotcar"""
