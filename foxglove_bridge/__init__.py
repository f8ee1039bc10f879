"""Foxglove: the fleet's messages in encodings the Foxglove app decodes, from a recording or live.

``channels`` converts a fleet message into Foxglove channels (shared), ``export``
rewrites a recording (``fdi export``) and ``live`` is the service ``fdi up
--foxglove`` starts: a Zenoh subscriber serving the same channels on a WebSocket.
"""
