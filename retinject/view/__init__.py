"""The live view of a running daemon (issue 18): Foxglove WebSocket and a browser operator console.

An upper layer (it imports ``rt`` and the vocabulary; ``rt`` never imports it): the daemon starts it as its
own process, ``python -m retinject.view`` (``retinject.rt.daemon.viewlink``), with ``retinject run --view`` or
``view.enabled``. Modules: ``source`` (seqlock reads of the daemon's slots), ``scene`` (what is drawn),
``foxglove_out`` (the Foxglove server and its channels), ``protocol`` and ``console`` (the browser page's
WebSocket and its checks), ``app`` (the loop), ``static/console.html`` (the page).
"""
