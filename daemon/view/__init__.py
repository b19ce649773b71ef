"""``visemespace view``: a local web page showing the daemon's stream (or a file) as a moving face.

Modules: :mod:`.contours` (feature-point contours, shared with the plots and previews), :mod:`.faces` (the
face a frame shows: space markers from the pcs, the others from their FAPs), :mod:`.geometry`
(the model as JSON for the page), :mod:`.fappanel` (the FAP panel's MPEG-4 groups and reference ranges),
:mod:`.tracks` (files as frame tracks), :mod:`.server` (the aiohttp HTTP + WebSocket server). The page itself
is ``static/`` (plain HTML, CSS and JavaScript: 2-D canvases and HTML rows; no build step, no network). See
docs/view.md.
"""
