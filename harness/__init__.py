from drivers import native as _native

__path__ = _native.extend(__path__, __name__)  # the compiled build first, when fresh
