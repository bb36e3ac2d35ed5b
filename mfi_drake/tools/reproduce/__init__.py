"""tools/reproduce"""
