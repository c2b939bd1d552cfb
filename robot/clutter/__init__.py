"""The clutter-removal benchmark: several objects on the table, removed one grasp at a time.

``scene`` (the multi-object scene), ``layout`` (pile and packed layouts), ``perception`` (every
object segmented, from depth or the simulator's masks), ``episode`` (attempts until the table is
clear), ``metrics`` (GSR and DR), ``benchmark`` (scenes, records, summary: ``evaluate.py
clutter``). docs/design.md section 6 describes the protocol.
"""
