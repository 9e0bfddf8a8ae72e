"""(populated by later work)"""
