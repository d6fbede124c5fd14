"""Secure sessions: the key material of Zenoh mutual TLS.

Every palpate process of a secure session holds a certificate whose common
name (CN) is its role (``master``, ``slave``, ``operator``, ...) and the
session's certificate authority (CA) that signed it; Zenoh checks both ends
of every link against that CA, and the access-control rules are keyed on
the CN.  :mod:`teleop.security.keys` makes the CA and the role
certificates (``palpate keys``) and checks one identity before Zenoh ever
sees it (docs/security.md).
"""
