"""``pfcdob studio``: a local web app to design PFC+DOB by looking, and to watch a run.

:mod:`pfcdob.studio.compute` holds what the page computes (the experiments of a
design, the population, the exports) and checks the JSON it is sent;
:mod:`pfcdob.studio.app` serves it (Starlette on uvicorn, assets from the
package); :mod:`pfcdob.studio.live` attaches to a ``pfcdob run --control``
channel. Needs the optional extra ``pfcdob[studio]``. See docs/studio.md.
"""
