"""Feature tools: each wires one feature's panel to the session, the controller and the view.

The main window creates the tools; a tool adds its dock, runs its core calls on
the controller's workers and draws its overlays. Keeping a feature's wiring in
its own module keeps the window about the window.
"""
