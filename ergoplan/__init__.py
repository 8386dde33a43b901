"""ergoplan"""
