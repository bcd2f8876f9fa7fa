"""The voice channel: Alexa-skill webhook, REST dialogue API, robot-initiated prompts (docs/voice.md).

Import :func:`cellctl.voice_api.app.create_app` from ``cellctl.voice_api.app``; this package
``__init__`` stays light so that importing a submodule (e.g. the intent grammar) does not pull
in the web stack.
"""
