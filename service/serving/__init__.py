"""The serving path, bottom to top: the frame contract (:mod:`.frames`), technique pools of threads or
worker processes (:mod:`.pools`, :mod:`.technique_process`), per-robot sequence sessions
(:mod:`.sessions`) and the per-frame pipeline (:mod:`.localizer`). Transports (``service.rpc``,
``service.api``) sit on top; no module here imports one of them.
"""
