"""The crew's console: ``rdcr console``, a local web server with one live page of the site.

``view`` shapes what the page shows (the site's scene, the live state, alarms, the workspace at the current
height, the site map), ``requests`` the few messages the page may send (watch, stop, e-stop), ``server`` the
aiohttp server and its link to the coordinator; ``static/`` is the page itself (plain HTML, CSS, JS and SVG,
nothing fetched from elsewhere).
"""
