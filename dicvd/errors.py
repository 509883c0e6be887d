"""The one exception type for errors a user can cause.

Every message names the input (file, key, channel, camera) and, where there is one, the fix.
Code that raises it must not have written anything half-done to the store.
"""


class DicvdError(Exception):
    """A user-caused error: bad file, missing channel, wrong key, too few features.

    Examples
    --------
    >>> raise DicvdError("daq.csv: no channel 'trigger'; channels are ['time_s', 'v']")
    Traceback (most recent call last):
    ...
    dicvd.errors.DicvdError: daq.csv: no channel 'trigger'; channels are ['time_s', 'v']
    """


class TransientError(DicvdError):
    """A condition that passes by itself (another process holds the stage's lock): the stage task
    is retried (tasks/stage.py). Never raised for a bad input or a bug, which a retry would hide."""
