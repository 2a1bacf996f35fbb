"""The live web dashboard of a run (a Zenoh client) and the state it draws. See server.py."""
